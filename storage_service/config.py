"""Configuration of the storage service (the NeverEnding Storage)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from storage_service.assembler import PartialLimits
from wire.bus import BusConfig
from wire.keys import ACTOR_PATTERN_RE
from wire.messages import check_identifier


@dataclass(frozen=True)
class StorageConfig:
    bus: BusConfig
    """How to join the bus; storage usually listens and actors connect."""
    data_dir: Path = Path("data")
    """Episode files go to <data_dir>/episodes/, SQLite metadata to <data_dir>/nes.sqlite3."""
    db_url: str | None = None
    """Metadata database: None for SQLite under data_dir, or postgresql://user@host:port/db."""
    storage_id: str = "storage-0"
    """Names this process on the bus (liveliness, status, errors) and in the metadata: each episode row
    records the storage holding its file (several storages may share one PostgreSQL; docs/CLUSTER.md)."""
    actors: tuple[str, ...] = ("*",)
    """This storage's share of the episodes: the actors (ids, or patterns with `$*`) whose episode keys it
    ingests and acknowledges; ("*",) is every actor. Storages sharing a database must have disjoint shares."""
    require_identity: bool = False
    """With certificates: take episode data only signed by a process certificate (`flywheel certs --ids
    actor:<id>`), never by a role-wide one that any actor may hold. Episode data signed by a process
    certificate is taken only under its own actor id whether or not this is set."""
    incomplete_after_s: float = 120.0
    """A partial episode not heard of for this long is recorded as incomplete."""
    queue_size: int = 1024
    """Messages buffered between Zenoh and the ingest loop; when full, publishers block."""
    inbox_bytes: int = 128 << 20
    """Bytes buffered between Zenoh and the ingest loop (one message is always let in); beyond, publishers block."""
    commit_threads: int = 2
    """Threads making ready episodes durable (zstd, file writes and fsync release the GIL)."""
    poll_timeout_s: float = 0.2
    """Longest a loop step waits for a message, so a stop request is noticed."""
    max_episode_bytes: int = PartialLimits.max_episode_bytes
    """Encoded bytes one episode may hold in memory before its end; a batch over it is refused."""
    max_partial_bytes: int = PartialLimits.max_total_bytes
    """Encoded bytes all partial episodes may hold together; beyond it the quietest are recorded incomplete."""
    max_batches_per_episode: int = PartialLimits.max_batches
    """Batches one episode may have; an end declaring more is rejected."""
    query_threads: int = 4
    """NES queries answered at once, each on its own read-only connection; up to 4x more wait their turn."""
    query_timeout_s: float = 10.0
    """A query running longer is cancelled and answered with a QueryTimeout error."""
    max_reply_bytes: int = 16 << 20
    """Most bytes of one nes/query reply; rows beyond are cut and the reply says `truncated`."""

    def __post_init__(self) -> None:
        check_identifier("storage_id", self.storage_id)
        if isinstance(self.actors, str) or not self.actors or len(set(self.actors)) != len(self.actors):
            raise ValueError("actors must be a non-empty list of distinct actor ids or patterns")
        object.__setattr__(self, "actors", tuple(self.actors))
        for pattern in self.actors:
            if not isinstance(pattern, str) or not ACTOR_PATTERN_RE.match(pattern):
                raise ValueError(f"actors: {pattern!r} is not an actor id, `*`, or a pattern with `$*` such as "
                                 "'robot1-$*' (letters, digits, _ . - and $*, at most 64 characters)")
        if "*" in self.actors and len(self.actors) > 1:
            raise ValueError("actors: `*` (every actor) already holds the other patterns given with it")
        if not isinstance(self.require_identity, bool):
            raise ValueError("require_identity must be true or false")
        if self.require_identity and not self.bus.tls_cert:
            raise ValueError("require_identity needs certificates (--tls-ca, --tls-cert, --tls-key): without them "
                             "nothing is signed and no identity can be checked")
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        if self.incomplete_after_s <= 0 or self.poll_timeout_s <= 0:
            raise ValueError("incomplete_after_s and poll_timeout_s must be positive")
        if not 1 <= self.commit_threads <= 16:
            raise ValueError("commit_threads must be in [1, 16]")
        if not 1 <= self.query_threads <= 64 or self.query_timeout_s <= 0:
            raise ValueError("query_threads must be in [1, 64] and query_timeout_s positive")
        if not 1024 <= self.max_reply_bytes <= 1 << 30:
            raise ValueError("max_reply_bytes must be in [1024, 2^30]")
        self.partial_limits  # validates the three limits
        if self.queue_size < 1 or self.inbox_bytes < 1:
            raise ValueError("queue_size and inbox_bytes must be >= 1")
        if self.db_url is not None and not self.db_url.startswith(("sqlite:///", "postgresql://", "postgres://")):
            raise ValueError(f"db_url must be sqlite:///PATH or postgresql://..., got {self.db_url!r}")

    @property
    def partial_limits(self) -> PartialLimits:
        return PartialLimits(max_episode_bytes=self.max_episode_bytes, max_batches=self.max_batches_per_episode,
                             max_total_bytes=self.max_partial_bytes)

    @property
    def episodes_dir(self) -> Path:
        return self.data_dir / "episodes"
