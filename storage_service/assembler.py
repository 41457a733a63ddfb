"""Assembling episodes from their messages as they arrive: pure logic, no I/O.

Storage feeds every validated message in; the assembler says when an episode is ready to be made
durable (complete, or an actor's own `aborted` end), when it can never be stored (`EpisodeRejected`:
storage answers with a `rejected` Ack), and which partial episodes have gone stale or must make room.
Resends are harmless: a batch is keyed by its index, and a repeated start, batch or end is taken
only if it is the same bytes as the copy held. The first copy of each message wins: a different start,
end, or batch where a good one is held (a second sender under the same episode id) is refused alone,
as a `conflict`. A ready episode carries `content_sha256`, a digest of its messages' bytes in order,
which is how storage tells a resend (a `duplicate`) from a different episode under a stored id.

A message that does not fit what is held of its episode (a batch against its start, a batch beyond
its end) is refused alone, with a `WireError`; everything already accepted of the episode stays, so a
good copy (a resend) can still complete it. Once the end has arrived and only refused batches are
missing, or the end disagrees with the batches, the episode is rejected whole and forgotten.

What partial episodes may hold is bounded (`PartialLimits`): bytes and batches per episode (over
either, the episode is rejected) and bytes across all of them (over it, the quietest partial episodes
are evicted: storage records them incomplete, and a resend completes them later).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

from wire import codec
from wire.errors import WireError
from wire.messages import EndReason, EpisodeEnd, EpisodeStart, StepBatch, check_batch_matches_start
from wire.signing import UNVERIFIED, Sender

MAX_REFUSALS_NAMED = 4  # refused batches a rejection's reason lists by index
MAX_REFUSALS = 64  # refused batches one partial episode remembers; beyond, the episode is rejected


class EpisodeRejected(WireError):
    """The episode can never be stored from these messages; the assembler has forgotten it."""


@dataclass(frozen=True)
class PartialLimits:
    max_episode_bytes: int = 256 << 20
    """Encoded bytes one partial episode may hold (a 201-step three-camera cage episode is ~20 MB)."""
    max_batches: int = 10_000
    """Batches one episode may have; an end declaring more is rejected."""
    max_total_bytes: int = 1 << 30
    """Encoded bytes all partial episodes together may hold."""

    def __post_init__(self) -> None:
        if not 1 <= self.max_batches <= 1_000_000:
            raise ValueError("max_batches_per_episode must be in [1, 1000000]")
        if not 1024 <= self.max_episode_bytes <= self.max_total_bytes:
            raise ValueError("max_episode_bytes must be at least 1024 and at most max_partial_bytes")


@dataclass
class Partial:
    """What has arrived of one episode so far."""

    episode_id: str
    actor_id: str
    start: EpisodeStart | None = None
    batches: dict[int, StepBatch] = field(default_factory=dict)
    sizes: dict[int, int] = field(default_factory=dict)  # encoded bytes of each held batch
    refused: dict[int, str] = field(default_factory=dict)  # batch index -> why its last copy was refused
    end: EpisodeEnd | None = None
    last_seen_s: float = 0.0
    nbytes: int = 0
    digests: dict[int | str, bytes] = field(default_factory=dict)  # "start", batch index, "end" -> SHA-256 of its bytes
    sender: Sender | None = None  # who signed its first message; every later one must come from the same certificate

    def is_whole(self) -> bool:
        # Every held batch index is < end.num_batches (enforced on arrival), so a count suffices:
        # no check may cost O(declared batches).
        return self.start is not None and self.end is not None and len(self.batches) == self.end.num_batches

    def only_refused_missing(self) -> bool:
        """The end is here and each batch still missing was refused: no copy that fits has arrived."""
        if self.end is None or not self.refused:
            return False
        missing_refused = sum(1 for i in self.refused if i < self.end.num_batches and i not in self.batches)
        return missing_refused == self.end.num_batches - len(self.batches)


@dataclass(frozen=True)
class ReadyEpisode:
    start: EpisodeStart
    batches: tuple[StepBatch, ...]
    end: EpisodeEnd
    complete: bool  # False for an actor's `aborted` end: stored, but never as complete
    content_sha256: str = ""
    """SHA-256 of the SHA-256 digests of the start's, each batch's (in order) and the end's encoded bytes."""
    writer_role: str = UNVERIFIED.role
    """The role of the certificate that signed its messages ("unverified" without certificates)."""


class EpisodeAssembler:
    def __init__(self, *, max_partials: int = 256, limits: PartialLimits = PartialLimits(), clock=time.monotonic) -> None:
        self.max_partials = max_partials
        self.limits = limits
        self._clock = clock
        self._partials: dict[str, Partial] = {}
        self._evicted: list[Partial] = []
        self.nbytes = 0  # encoded bytes held across all partial episodes

    def __len__(self) -> int:
        return len(self._partials)

    def __contains__(self, episode_id: str) -> bool:
        return episode_id in self._partials

    def _partial(self, episode_id: str, actor_id: str) -> Partial:
        p = self._partials.get(episode_id)
        if p is None:
            p = self._partials[episode_id] = Partial(episode_id, actor_id)
        if p.actor_id != actor_id:
            raise WireError("actor_id", f"episode {episode_id} already arrived from actor {p.actor_id}")
        p.last_seen_s = self._clock()
        return p

    def add(self, actor_id: str, msg: EpisodeStart | StepBatch | EpisodeEnd, nbytes: int = 0,
            digest: bytes | None = None, sender: Sender = UNVERIFIED) -> ReadyEpisode | None:
        """Take one message (`digest`: SHA-256 of its encoded bytes; `sender`: who signed it); return the
        episode if it is now ready.

        Raises WireError if the message is refused (what was held of the episode stays), and
        EpisodeRejected if the episode can never be stored (nothing of it is held any more).
        """
        p = self._partial(msg.episode_id, actor_id)
        if p.sender is None:
            p.sender = sender
        elif p.sender != sender:  # with certificates: another process putting under this episode's keys
            raise WireError("sender", f"episode {msg.episode_id} is being sent by another certificate "
                            f"({sender.role}, not the {p.sender.role} that sent its first message); the first stands")
        digest = digest if digest is not None else hashlib.sha256(codec.encode(msg)).digest()
        part = "start" if isinstance(msg, EpisodeStart) else "end" if isinstance(msg, EpisodeEnd) else msg.batch_index
        held = p.digests.get(part)
        if held is not None and held != digest and (not isinstance(part, int) or part in p.batches):
            name = f"batch {part}" if isinstance(part, int) else f"an {part}" if part == "end" else "a start"
            raise WireError("conflict", f"{name} different from the one held arrived for episode {msg.episode_id}; "
                            "the first copy stands")
        if isinstance(msg, EpisodeStart):
            if msg.actor_id != actor_id:
                raise WireError("actor_id", f"start says actor {msg.actor_id}, key says {actor_id}")
            p.start = msg
            p.digests["start"] = digest
            refused = []
            for index, b in sorted(p.batches.items()):  # batches that came first, checked now
                try:
                    check_batch_matches_start(msg, b)
                except WireError as e:
                    self._drop_batch(p, index)
                    p.refused[index] = str(e)
                    refused.append(f"batch {index}: {e}")
            if len(p.refused) > MAX_REFUSALS:
                self._reject(p, WireError("batch", f"more than {MAX_REFUSALS} of its batches were refused"))
            if refused:
                self._refused(p, WireError("batch", "; ".join(refused[:MAX_REFUSALS_NAMED])))
        elif isinstance(msg, StepBatch):
            self._add_batch(p, msg, nbytes)
            p.digests[msg.batch_index] = digest
        else:
            self._add_end(p, msg)
            p.digests["end"] = digest
        return self._ready(p)

    def _add_batch(self, p: Partial, msg: StepBatch, nbytes: int) -> None:
        index = msg.batch_index
        if index >= self.limits.max_batches:  # never held, and no end that names it can be stored
            raise WireError("batch_index", f"batch {index} is beyond max_batches_per_episode ({self.limits.max_batches})")
        if p.end is not None and index >= p.end.num_batches:
            raise WireError("batch_index", f"batch {index} is beyond the end's {p.end.num_batches} batches")
        problem = None
        if p.start is not None:
            try:
                check_batch_matches_start(p.start, msg)
            except WireError as e:
                problem = e
        held = p.nbytes - p.sizes.get(index, 0) + nbytes
        if problem is None and held > self.limits.max_episode_bytes:
            problem = WireError("episode", f"{held} bytes would be held before its end, over max_episode_bytes "
                                f"({self.limits.max_episode_bytes})")
        if problem is not None:
            if index not in p.batches:  # a good copy already held wins over a bad one
                if len(p.refused) >= MAX_REFUSALS:
                    self._reject(p, WireError("batch", f"more than {MAX_REFUSALS} of its batches were refused"))
                p.refused[index] = str(problem)
            self._refused(p, WireError(problem.field, f"batch {index}: {problem.problem}"))
        self._drop_batch(p, index)
        p.batches[index] = msg
        p.sizes[index] = nbytes
        p.nbytes += nbytes
        self.nbytes += nbytes
        p.refused.pop(index, None)
        self._make_room(keep=p)

    def _add_end(self, p: Partial, msg: EpisodeEnd) -> None:
        if msg.num_batches > self.limits.max_batches:
            self._reject(p, WireError("num_batches", f"the end declares {msg.num_batches} batches, over "
                                      f"max_batches_per_episode ({self.limits.max_batches})"))
        beyond = [i for i in p.batches if i >= msg.num_batches]
        if beyond:
            self._reject(p, WireError("num_batches", f"the end declares {msg.num_batches} batches, "
                                      f"but batch {max(beyond)} arrived"))
        if msg.num_steps == 0 and msg.end_reason != EndReason.ABORTED:
            self._reject(p, WireError("num_steps", f"the end has no time steps, but says {msg.end_reason}: "
                                      "an episode has at least its FIRST step"))
        p.end = msg
        if p.only_refused_missing():
            self._refused(p, WireError("batch", "no copy that fits has arrived"))

    def _refused(self, p: Partial, error: WireError) -> None:
        """Refuse the message in hand; reject the episode instead if nothing that fits can still come."""
        if p.only_refused_missing():
            named = sorted(i for i in p.refused if i not in p.batches)[:MAX_REFUSALS_NAMED]
            reasons = "; ".join(f"batch {i} refused ({p.refused[i]})" for i in named)
            self._reject(p, WireError(error.field, reasons))
        raise error

    def _reject(self, p: Partial, error: WireError) -> None:
        self.discard(p.episode_id)
        raise EpisodeRejected(error.field, f"episode {p.episode_id} rejected: {error.problem}")

    def _drop_batch(self, p: Partial, index: int) -> None:
        if p.batches.pop(index, None) is not None:
            size = p.sizes.pop(index)
            p.nbytes -= size
            self.nbytes -= size

    def _make_room(self, keep: Partial) -> None:
        """Evict the quietest other partial episodes while all of them hold more than the cap."""
        if self.nbytes <= self.limits.max_total_bytes:
            return
        for p in sorted(self._partials.values(), key=lambda q: q.last_seen_s):
            if self.nbytes <= self.limits.max_total_bytes:
                return
            if p is not keep:
                self.discard(p.episode_id)
                self._evicted.append(p)

    def _ready(self, p: Partial) -> ReadyEpisode | None:
        if not p.is_whole():
            return None
        batches = tuple(p.batches[i] for i in range(p.end.num_batches))
        next_step = 0
        for b in batches:
            if b.first_step != next_step:
                self._reject(p, WireError("first_step", f"batch {b.batch_index} starts at {b.first_step}, "
                                          f"expected {next_step}"))
            next_step += b.num_steps
        if next_step != p.end.num_steps:
            self._reject(p, WireError("num_steps", f"the end says {p.end.num_steps} steps, the batches hold {next_step}"))
        complete = p.end.end_reason != EndReason.ABORTED and (not batches or batches[-1].is_last)
        content = hashlib.sha256(b"".join([p.digests["start"], *(p.digests[i] for i in range(len(batches))),
                                           p.digests["end"]])).hexdigest()
        self.discard(p.episode_id)
        return ReadyEpisode(p.start, batches, p.end, complete, content, p.sender.role)

    def discard(self, episode_id: str) -> None:
        p = self._partials.pop(episode_id, None)
        if p is not None:
            self.nbytes -= p.nbytes

    def evicted(self) -> list[Partial]:
        """Remove and return the partial episodes evicted to keep within `max_total_bytes`."""
        out, self._evicted = self._evicted, []
        return out

    def stale(self, older_than_s: float) -> list[Partial]:
        """Remove and return partial episodes not heard of for `older_than_s` (or beyond capacity)."""
        now = self._clock()
        out = [p for p in self._partials.values() if now - p.last_seen_s >= older_than_s]
        overflow = len(self._partials) - len(out) - self.max_partials
        if overflow > 0:
            rest = sorted((p for p in self._partials.values() if p not in out), key=lambda p: p.last_seen_s)
            out += rest[:overflow]
        for p in out:
            self.discard(p.episode_id)
        return out
