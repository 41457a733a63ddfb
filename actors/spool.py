"""An actor's on-disk spool: every episode stays here, encoded, until storage says it is durable.

Layout under the spool directory:
  <episode_id>.part   the episode being produced: length-prefixed encoded messages, appended
  <episode_id>.ep     a finished episode (start, batches, end), fsynced, renamed from .part
  dead/<episode_id>.ep      a finished episode storage rejected (a `rejected` Ack): moved aside, kept,
  dead/<episode_id>.reason  never resent, never deleted by Flywheel; .reason holds the Ack's detail
Each frame is a u32 little-endian length followed by one wire message. A `.part` left by a crash
is closed on the next start with an `aborted` EpisodeEnd covering the steps it holds, so storage can
record it as incomplete; it is never passed off as complete.
"""

from __future__ import annotations

import logging
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path

from wire import codec
from wire.episode_file import fsync_dir
from wire.errors import WireError
from wire.messages import EndReason, EpisodeEnd, EpisodeStart, Message, StepBatch

log = logging.getLogger(__name__)

FRAME = struct.Struct("<I")
PART, DONE = ".part", ".ep"
DEAD_LETTERS = "dead"


def read_frames(path: Path) -> Iterator[bytes]:
    """The complete frames of a spool file; a torn final frame (crash mid-append) is ignored."""
    data = path.read_bytes()
    pos = 0
    while pos + FRAME.size <= len(data):
        (n,) = FRAME.unpack_from(data, pos)
        if pos + FRAME.size + n > len(data):
            break
        yield data[pos + FRAME.size : pos + FRAME.size + n]
        pos += FRAME.size + n


class Spool:
    """Durable per-actor episode spool. Not thread-safe: one actor loop owns it."""

    def __init__(self, directory: str | os.PathLike, *, fsync_batches: bool = False) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.fsync_batches = fsync_batches
        self._part = None  # open file of the episode in progress
        self._part_id: str | None = None

    # --- writing the episode in progress -----------------------------------------------------
    def append(self, msg: Message, payload: bytes | None = None) -> bytes:
        """Spool one message of the current episode; returns its encoded bytes."""
        payload = payload if payload is not None else codec.encode(msg)
        if isinstance(msg, EpisodeStart):
            if self._part is not None:
                raise RuntimeError(f"episode {self._part_id} was never ended")
            self._part_id = msg.episode_id
            self._part = open(self.directory / f"{msg.episode_id}{PART}", "wb")
        elif self._part is None or getattr(msg, "episode_id", None) != self._part_id:
            raise RuntimeError("message for an episode that is not in progress")
        self._part.write(FRAME.pack(len(payload)) + payload)
        # Every frame reaches the OS before it is published, so a SIGKILLed actor's `.part` holds all
        # it sent (fsync on top guards against a machine crash; the start and end always get one).
        self._part.flush()
        if isinstance(msg, EpisodeEnd):
            self._seal()
        elif self.fsync_batches or isinstance(msg, EpisodeStart):
            os.fsync(self._part.fileno())
        return payload

    def _seal(self) -> None:
        self._part.flush()
        os.fsync(self._part.fileno())
        self._part.close()
        os.replace(self.directory / f"{self._part_id}{PART}", self.directory / f"{self._part_id}{DONE}")
        fsync_dir(self.directory)
        self._part, self._part_id = None, None

    # --- the finished, unacknowledged episodes -----------------------------------------------
    def pending(self) -> list[str]:
        """Episode ids of finished episodes not yet acknowledged, oldest first."""
        files = sorted(self.directory.glob(f"*{DONE}"), key=lambda p: p.stat().st_mtime_ns)
        return [p.stem for p in files]

    def frames(self, episode_id: str) -> list[bytes]:
        return list(read_frames(self.directory / f"{episode_id}{DONE}"))

    def acknowledge(self, episode_id: str) -> bool:
        """Storage has it: forget the episode. False if it was not spooled (a duplicate ack)."""
        try:
            (self.directory / f"{episode_id}{DONE}").unlink()
            return True
        except FileNotFoundError:
            return False

    def dead_letter(self, episode_id: str, reason: str) -> bool:
        """Storage rejected this finished episode: move it to dead/ with its reason, where it stays (a
        person decides what to do with it) and is not resent. False if it is not a pending episode (the
        one in progress, one acknowledged, or one moved already)."""
        dead = self.directory / DEAD_LETTERS
        dead.mkdir(exist_ok=True)
        try:
            os.replace(self.directory / f"{episode_id}{DONE}", dead / f"{episode_id}{DONE}")
        except FileNotFoundError:
            return False
        with open(dead / f"{episode_id}.reason", "w") as f:
            f.write(reason.rstrip() + "\n")
            f.flush()
            os.fsync(f.fileno())
        fsync_dir(dead)
        fsync_dir(self.directory)
        return True

    def dead_letters(self) -> list[str]:
        """Episode ids moved aside as dead letters, oldest first."""
        files = sorted((self.directory / DEAD_LETTERS).glob(f"*{DONE}"), key=lambda p: p.stat().st_mtime_ns)
        return [p.stem for p in files]

    def __len__(self) -> int:
        return len(self.pending())

    # --- crash recovery --------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Seal every `.part` left by a crash with an `aborted` end; returns their episode ids."""
        recovered = []
        for path in sorted(self.directory.glob(f"*{PART}")):
            frames = list(read_frames(path))
            messages = []
            for frame in frames:
                try:
                    messages.append(codec.decode(frame))
                except WireError:
                    break  # keep what precedes a corrupt frame
            if not messages or not isinstance(messages[0], EpisodeStart):
                log.warning("spool: dropping %s, it holds no episode start", path.name)
                path.unlink()
                continue
            batches = [m for m in messages[1:] if isinstance(m, StepBatch)]
            # Only a gap-free run of batches from step 0 is kept.
            kept, next_step = [], 0
            for b in batches:
                if b.first_step != next_step:
                    break
                kept.append(b)
                next_step += b.num_steps
            start = messages[0]
            end = EpisodeEnd(
                episode_id=start.episode_id,
                num_steps=next_step,
                num_batches=len(kept),
                end_reason=EndReason.ABORTED,
                env_success=bool(any(b.env_success.any() for b in kept)),
                total_reward=float(sum(float(b.reward.sum()) for b in kept)),
                end_time_ns=time.time_ns(),
            )
            with open(path, "wb") as f:
                for msg in (start, *kept, end):  # the codec is canonical: same bytes as first sent
                    frame = codec.encode(msg)
                    f.write(FRAME.pack(len(frame)) + frame)
                f.flush()
                os.fsync(f.fileno())
            os.replace(path, self.directory / f"{start.episode_id}{DONE}")
            log.warning("spool: episode %s was cut off after %d steps; sealed as aborted", start.episode_id, next_step)
            recovered.append(start.episode_id)
        return recovered

    def close(self) -> None:
        """Leave the episode in progress as `.part` (recovered as aborted on the next start)."""
        if self._part is not None:
            self._part.close()
            self._part, self._part_id = None, None
