"""Reading NES: episodes (metadata and decoded steps) for an SQL query, locally or over the bus.

    nes = NesReader("data")                       # or NesReader("data", "postgresql://...")
    for episode in nes.episodes("SELECT episode_id FROM episodes WHERE task = ? AND complete", ["lift_green"]):
        episode.row.task, episode.data().steps.reward

    with open_session(bus) as session:          # a remote tool, no access to the files
        result = query_over_bus(session, Keys("default"), "SELECT task, count(*) FROM episodes GROUP BY task")
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from storage_service.metadata import EpisodeRow, QueryResult, open_metadata
from wire.episode_file import EpisodeData, read_episode_file
from wire.keys import Keys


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

    def query(self, sql: str, params: Sequence = (), max_rows: int = 10_000) -> QueryResult:
        return self.metadata.query(sql, params, max_rows=max_rows)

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


class RemoteQueryError(RuntimeError):
    pass


def query_over_bus(session: zenoh.Session, keys: Keys, sql: str, params: Sequence = (), *,
                   max_rows: int = 10_000, timeout_s: float = 10.0) -> QueryResult:
    """Run a read-only query on the storage service through its `nes/query` queryable."""
    request = json.dumps({"sql": sql, "params": list(params), "max_rows": max_rows}).encode()
    for reply in session.get(keys.nes_query(), payload=request, timeout=timeout_s):
        if reply.ok is not None:
            body = json.loads(reply.ok.payload.to_bytes())
            return QueryResult(columns=body["columns"], rows=[tuple(r) for r in body["rows"]])
        raise RemoteQueryError(reply.err.payload.to_string())
    raise RemoteQueryError(f"no storage answered on {keys.nes_query()} within {timeout_s} s")
