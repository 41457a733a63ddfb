"""Reading NES on this machine: episodes (metadata and decoded steps) for an SQL query.

    nes = NesReader("data")                       # or NesReader("data", "postgresql://...")
    for episode in nes.episodes("SELECT episode_id FROM episodes WHERE task = ? AND complete", ["lift_green"]):
        episode.row.task, episode.data().steps.reward

Remote processes (no access to the files) use `wire.nes.NesClient` over the bus instead.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from storage_service.metadata import EpisodeRow, QueryResult, open_metadata
from wire.episode_file import EpisodeData, read_episode_file


@dataclass(frozen=True)
class StoredEpisode:
    row: EpisodeRow
    path: Path | None  # None for an incomplete episode recorded without data

    def data(self) -> EpisodeData:
        """Read and decode the episode's file (start, end, every step)."""
        if self.path is None:
            raise FileNotFoundError(f"episode {self.row.episode_id} has no data file")
        return read_episode_file(self.path)


class NesReader:
    """Read-only access to a store on this machine."""

    def __init__(self, data_dir: str | os.PathLike, db_url: str | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.metadata = open_metadata(db_url, self.data_dir)

    def query(self, sql: str, params: Sequence = (), max_rows: int = 10_000, max_bytes: int | None = None) -> QueryResult:
        """Rows of a read-only query; `truncated` says if `max_rows` or `max_bytes` cut them."""
        return self.metadata.query(sql, params, max_rows=max_rows, max_bytes=max_bytes)

    def episodes(self, sql: str, params: Sequence = (), max_rows: int = 10_000) -> Iterator[StoredEpisode]:
        """The episodes whose ids the query's `episode_id` column returns, in its order."""
        result = self.query(sql, params, max_rows)
        if "episode_id" not in result.columns:
            raise ValueError("the query must return an episode_id column")
        column = result.columns.index("episode_id")
        for values in result.rows:
            row = self.metadata.get_episode(values[column])
            if row is None:
                continue
            yield StoredEpisode(row, self.data_dir / row.file_path if row.file_path else None)

    def close(self) -> None:
        self.metadata.close()

    def __enter__(self) -> NesReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

