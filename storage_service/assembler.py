"""Assembling episodes from their messages as they arrive: pure logic, no I/O.

Storage feeds every validated message in; the assembler says when an episode is ready to be made
durable (complete, or an actor's own `aborted` end) and which partial episodes have gone stale.
Resends are harmless: a batch is keyed by its index, a repeated start or end replaces an identical one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from wire.errors import WireError
from wire.messages import EndReason, EpisodeEnd, EpisodeStart, StepBatch, check_batch_matches_start


@dataclass
class Partial:
    """What has arrived of one episode so far."""

    episode_id: str
    actor_id: str
    start: EpisodeStart | None = None
    batches: dict[int, StepBatch] = field(default_factory=dict)
    end: EpisodeEnd | None = None
    last_seen_s: float = 0.0
    nbytes: int = 0

    def missing_batches(self) -> list[int]:
        if self.end is None:
            return []
        return [i for i in range(self.end.num_batches) if i not in self.batches]


@dataclass(frozen=True)
class ReadyEpisode:
    start: EpisodeStart
    batches: tuple[StepBatch, ...]
    end: EpisodeEnd
    complete: bool  # False for an actor's `aborted` end: stored, but never as complete


class EpisodeAssembler:
    def __init__(self, *, max_partials: int = 256, clock=time.monotonic) -> None:
        self.max_partials = max_partials
        self._clock = clock
        self._partials: dict[str, Partial] = {}

    def __len__(self) -> int:
        return len(self._partials)

    def _partial(self, episode_id: str, actor_id: str) -> Partial:
        p = self._partials.get(episode_id)
        if p is None:
            p = self._partials[episode_id] = Partial(episode_id, actor_id)
        if p.actor_id != actor_id:
            raise WireError("actor_id", f"episode {episode_id} already arrived from actor {p.actor_id}")
        p.last_seen_s = self._clock()
        return p

    def add(self, actor_id: str, msg: EpisodeStart | StepBatch | EpisodeEnd, nbytes: int = 0) -> ReadyEpisode | None:
        """Take one message; return the episode if it is now ready. Raises WireError if inconsistent."""
        p = self._partial(msg.episode_id, actor_id)
        if isinstance(msg, EpisodeStart):
            if msg.actor_id != actor_id:
                raise WireError("actor_id", f"start says actor {msg.actor_id}, key says {actor_id}")
            for b in p.batches.values():
                check_batch_matches_start(msg, b)
            p.start = msg
        elif isinstance(msg, StepBatch):
            if p.start is not None:
                check_batch_matches_start(p.start, msg)
            if msg.batch_index not in p.batches:
                p.nbytes += nbytes
            p.batches[msg.batch_index] = msg
        else:
            p.end = msg
        return self._ready(p)

    def _ready(self, p: Partial) -> ReadyEpisode | None:
        if p.start is None or p.end is None or p.missing_batches():
            return None
        batches = tuple(p.batches[i] for i in range(p.end.num_batches))
        next_step = 0
        for b in batches:
            if b.first_step != next_step:
                raise WireError("first_step", f"batch {b.batch_index} starts at {b.first_step}, expected {next_step}")
            next_step += b.num_steps
        if next_step != p.end.num_steps:
            raise WireError("num_steps", f"end says {p.end.num_steps} steps, batches hold {next_step}")
        complete = p.end.end_reason != EndReason.ABORTED and (not batches or batches[-1].is_last)
        del self._partials[p.episode_id]
        return ReadyEpisode(p.start, batches, p.end, complete)

    def __contains__(self, episode_id: str) -> bool:
        return episode_id in self._partials

    def discard(self, episode_id: str) -> None:
        self._partials.pop(episode_id, None)

    def stale(self, older_than_s: float) -> list[Partial]:
        """Remove and return partial episodes not heard of for `older_than_s` (or beyond capacity)."""
        now = self._clock()
        out = [p for p in self._partials.values() if now - p.last_seen_s >= older_than_s]
        overflow = len(self._partials) - len(out) - self.max_partials
        if overflow > 0:
            rest = sorted((p for p in self._partials.values() if p not in out), key=lambda p: p.last_seen_s)
            out += rest[:overflow]
        for p in out:
            del self._partials[p.episode_id]
        return out
