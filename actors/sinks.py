"""Where an actor's episode messages go. Every sink takes the messages of `run_episode` in order."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

from wire.episode_file import EpisodeFileWriter
from wire.messages import EpisodeEnd, EpisodeStart, Message, StepBatch


class EpisodeSink(Protocol):
    def send(self, msg: Message) -> None:
        """Take the next message of an episode (start, batches, end)."""

    def close(self) -> None:
        """Release resources; an episode not yet ended is abandoned."""


class McapDirectorySink:
    """Writes each episode as `<directory>/<episode_id>.mcap`, atomically, as it streams in."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._writer: EpisodeFileWriter | None = None
        self.written: list[Path] = []

    def send(self, msg: Message) -> None:
        if isinstance(msg, EpisodeStart):
            if self._writer is not None:
                self._writer.abort()
            self._writer = EpisodeFileWriter(self.directory / f"{msg.episode_id}.mcap", msg)
        elif isinstance(msg, StepBatch):
            self._require().add_batch(msg)
        elif isinstance(msg, EpisodeEnd):
            self.written.append(self._require().finish(msg))
            self._writer = None

    def _require(self) -> EpisodeFileWriter:
        if self._writer is None:
            raise RuntimeError("episode message before its EpisodeStart")
        return self._writer

    def close(self) -> None:
        if self._writer is not None:
            self._writer.abort()
            self._writer = None


class MemorySink:
    """Keeps every message (for tests and in-process experiments)."""

    def __init__(self) -> None:
        self.messages: list[Message] = []

    def send(self, msg: Message) -> None:
        self.messages.append(msg)

    def close(self) -> None:
        pass
