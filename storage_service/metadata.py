"""NES metadata: one SQL store of episodes, tags, reward sketches, reward models, annotations, policies.

    store = open_metadata(None, Path("data"))          # SQLite at data/nes.sqlite3
    store = open_metadata("postgresql://host/nes", data_dir)
    if store.record_episode(EpisodeRow.from_messages(start, end, file_path=..., file_bytes=...,
                                                     complete=True, stored_time_ns=time.time_ns())):
        ...  # newly durable: acknowledge
    store.query("SELECT task, count(*) FROM episodes GROUP BY task")   # read-only, enforced

Every write is one transaction, committed durably before the method returns (SQLite: WAL with
synchronous=FULL, so a returned call survives SIGKILL and power loss). SQL passed in by callers
(`query`, `count_episodes`) uses `?` parameter markers on both backends. Per-step value arrays are
stored as little-endian float32 blobs (`step_values`; VALUES is a reserved word in SQL).
"""

from __future__ import annotations

import json
import operator
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from urllib.parse import quote

import numpy as np

from storage_service.readonly import (
    PostgresReader,
    QueryError,
    ReaderPool,
    QueryResult,
    QueryTimeout,
    ReadOnlyViolation,
    SQLITE_MMAP_BYTES,
    SqliteReader,
    check_query,
    pages,
)
from storage_service.schema import (
    MIGRATIONS,
    POSTGRES,
    SCHEMA_VERSION,
    SQLITE,
    TAG_SUMMARY,
    TAG_SUMMARY_VERSION,
    Dialect,
    Execute,
    MetadataError,
    Migration,
    SchemaTooNewError,
    current_version,
    migrate,
    unpack_values,
    value_summary,
)
from wire.messages import EPISODE_ID_RE, EpisodeEnd, EpisodeStart, EpisodeType

__all__ = [
    "EpisodeRow", "MetadataStore", "MetadataError", "QueryError", "QueryResult", "QueryTimeout", "ReadOnlyViolation",
    "RewardModelRow", "SchemaTooNewError", "SketchRow", "PolicyRow", "StorageConflict", "StorageRow",
    "UnknownEpisodeError", "open_metadata",
    "SCHEMA_VERSION", "SQLITE_FILENAME", "MIGRATIONS", "current_version", "sqlite_url", "with_search_path",
]

SQLITE_FILENAME = "nes.sqlite3"


class UnknownEpisodeError(MetadataError, KeyError):
    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "unknown episode"


# ---------------------------------------------------------------------------------------------
# rows


@dataclass(frozen=True)
class EpisodeRow:
    """One row of `episodes`. End-of-episode fields are None while no EpisodeEnd was received."""

    episode_id: str
    task: str
    episode_type: str  # an `EpisodeType` value
    policy_name: str
    policy_version: int
    actor_id: str
    seed: int
    env_name: str
    env_config_hash: str
    condition: str
    start_time_ns: int
    end_time_ns: int | None
    num_steps: int | None
    env_success: bool | None
    total_reward: float | None
    end_reason: str | None
    complete: bool
    file_path: str  # relative to the data directory
    file_bytes: int
    stored_time_ns: int
    policy_config_json: str = "{}"  # the acting policy's settings, a JSON object (schema v4)
    content_sha256: str | None = None  # digest of the messages stored (assembler's ReadyEpisode; schema v5)
    writer_role: str = "unverified"  # the role that signed its messages (wire.signing; schema v6)
    storage_id: str = ""  # the storage service holding its file ('' for rows from before schema v8)

    def __post_init__(self) -> None:
        if not isinstance(self.episode_id, str) or not EPISODE_ID_RE.match(self.episode_id):
            raise ValueError(f"episode_id must be 32 lowercase hex characters, got {self.episode_id!r}")
        object.__setattr__(self, "episode_type", str(EpisodeType(self.episode_type)))
        if self.end_reason is not None:
            object.__setattr__(self, "end_reason", str(self.end_reason))
        object.__setattr__(self, "complete", bool(self.complete))
        if self.env_success is not None:
            object.__setattr__(self, "env_success", bool(self.env_success))
        path = Path(self.file_path)
        if path.is_absolute() or ".." in path.parts:
            raise ValueError(f"file_path must be relative to the data directory, got {self.file_path!r}")

    @classmethod
    def from_messages(
        cls, start: EpisodeStart, end: EpisodeEnd | None, *, file_path: str, file_bytes: int, complete: bool,
        stored_time_ns: int, num_steps: int | None = None, content_sha256: str | None = None,
        writer_role: str = "unverified", storage_id: str = "",
    ) -> EpisodeRow:
        """The row for an episode stored from `start` (and `end`, when it arrived).

        `num_steps` defaults to the end's count; pass the steps actually stored for an episode without one.
        """
        if end is not None and end.episode_id != start.episode_id:
            raise ValueError(f"end of {end.episode_id} does not belong to episode {start.episode_id}")
        return cls(
            episode_id=start.episode_id, task=start.task, episode_type=str(start.episode_type),
            policy_name=start.policy_name, policy_version=start.policy_version, actor_id=start.actor_id,
            seed=start.seed, env_name=start.env_name, env_config_hash=start.env_config_hash,
            condition=start.condition, start_time_ns=start.start_time_ns,
            end_time_ns=end.end_time_ns if end else None,
            num_steps=num_steps if num_steps is not None else (end.num_steps if end else None),
            env_success=end.env_success if end else None,
            total_reward=end.total_reward if end else None,
            end_reason=str(end.end_reason) if end else None,
            complete=complete, file_path=str(file_path), file_bytes=int(file_bytes), stored_time_ns=int(stored_time_ns),
            policy_config_json=start.policy_config_json, content_sha256=content_sha256, writer_role=writer_role,
            storage_id=storage_id,
        )


EPISODE_COLUMNS = tuple(f.name for f in fields(EpisodeRow))
_EPISODE_VALUES = operator.attrgetter(*EPISODE_COLUMNS)  # a row's values in column order; astuple deep-copies


@dataclass(frozen=True, eq=False)
class SketchRow:
    id: int
    episode_id: str
    annotator: str
    task: str
    values: np.ndarray  # (T,) float32 in [0, 1]
    created_time_ns: int


@dataclass(frozen=True)
class RewardModelRow:
    task: str
    version: int
    num_sketches: int
    metrics: dict
    created_time_ns: int


@dataclass(frozen=True)
class StorageRow:
    """One row of `storages` (schema v8): a storage service sharing this database, and what it ingests."""

    storage_id: str
    namespace: str
    actors: tuple[str, ...]  # the actor-id patterns of the episode keys it subscribes to (wire.keys)
    host: str
    data_dir: str
    registered_time_ns: int


class StorageConflict(MetadataError):
    """Another storage service (registered in this database, or running in the namespace) would own some of
    the same episodes, or holds this one's id."""


@dataclass(frozen=True)
class PolicyRow:
    name: str
    version: int
    learner_step: int
    sha256: str
    created_time_ns: int


def _pack(values: np.ndarray, name: str, *, unit_interval: bool) -> bytes:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1 or len(arr) == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array of per-step values, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or infinity")
    if unit_interval and ((arr < 0) | (arr > 1)).any():
        raise ValueError(f"{name} must lie in [0, 1]")
    return arr.astype("<f4").tobytes()


# ---------------------------------------------------------------------------------------------
# backends: how to open a transaction and a read-only query session; all SQL is in MetadataStore


class _SqliteBackend:
    dialect = SQLITE

    def __init__(self, path: Path, *, busy_timeout_ms: int, query_timeout_s: float, readers: int, reader_wait_s: float):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.busy_timeout_ms = busy_timeout_ms
        self.query_timeout_s = query_timeout_s
        self.conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=busy_timeout_ms / 1e3)
        self.conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
        if self.conn.execute("PRAGMA journal_mode = WAL").fetchone()[0].lower() != "wal":
            raise MetadataError(f"cannot put {path} in WAL mode")
        self.conn.execute("PRAGMA synchronous = FULL")  # fsync the WAL on every commit
        self.conn.execute("PRAGMA foreign_keys = ON")
        # A bulk insert into the random-keyed indexes (episode ids) of a large store thrashes the 2 MiB default.
        self.conn.execute("PRAGMA cache_size = -65536")  # KiB: 64 MiB
        self.conn.execute(f"PRAGMA mmap_size = {SQLITE_MMAP_BYTES}")
        self.lock = threading.Lock()
        # Their own connections: queries do not hold up episode commits, nor each other.
        self.readers = ReaderPool(lambda: SqliteReader(path, query_timeout_s, busy_timeout_ms), readers, reader_wait_s)

    @contextmanager
    def transaction(self, exclusive: bool = False) -> Iterator[Execute]:
        with self.lock:
            self.conn.execute("BEGIN IMMEDIATE")  # take the write lock now, not on first write
            try:
                yield lambda sql, params=(): self.conn.execute(sql, params)
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
            self.conn.execute("COMMIT")

    @contextmanager
    def reading(self) -> Iterator[Execute]:
        """Autocommit reads of our own tables on the writer connection (each statement sees the latest commit)."""
        with self.lock:
            yield lambda sql, params=(): self.conn.execute(sql, params)

    def executemany(self, sql: str, rows: list[tuple]) -> None:
        with self.transaction():
            self.conn.executemany(sql, rows)

    def insert_rows(self, table: str, columns: tuple[str, ...], rows: Iterable[tuple]) -> None:
        """New rows in one transaction (the row triggers keep episode_counts as they go)."""
        self.executemany(f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})",
                         list(rows))

    def read(self, sql: str, params: tuple, max_rows: int, max_bytes: int | None) -> QueryResult:
        return self.readers.execute(sql, params, max_rows, max_bytes)

    def optimize(self) -> None:
        with self.lock:
            self.conn.execute("ANALYZE")

    def integrity_check(self) -> bool:
        with self.lock:
            rows = self.conn.execute("PRAGMA integrity_check").fetchall()
        return rows == [("ok",)]

    def close(self) -> None:
        self.readers.close()
        with self.lock:
            self.conn.close()


class _PostgresBackend:
    dialect = POSTGRES

    def __init__(self, url: str, *, query_url: str | None, query_timeout_s: float, readers: int, reader_wait_s: float,
                 connect_timeout_s: float = 5.0):
        import psycopg

        try:
            self.conn = psycopg.connect(url, autocommit=True, connect_timeout=max(1, round(connect_timeout_s)))
        except psycopg.OperationalError as e:
            raise MetadataError(f"cannot connect to PostgreSQL: {str(e).strip().splitlines()[0]}") from None
        self.lock = threading.Lock()
        self.readers = ReaderPool(lambda: PostgresReader(query_url or url, query_timeout_s, connect_timeout_s),
                                  readers, reader_wait_s)

    @contextmanager
    def transaction(self, exclusive: bool = False) -> Iterator[Execute]:
        with self.lock, self.conn.transaction():
            cursor = self.conn.cursor()
            if exclusive:  # serialise migrations of this schema across processes
                cursor.execute("SELECT pg_advisory_xact_lock(1852142451, hashtext(current_schema()))")

            def execute(sql: str, params: tuple = ()):
                cursor.execute(POSTGRES.sql(sql), tuple(params) if params else None)
                return cursor

            yield execute

    @contextmanager
    def reading(self) -> Iterator[Execute]:
        with self.lock, self.conn.cursor() as cursor:
            def execute(sql: str, params: tuple = ()):
                cursor.execute(POSTGRES.sql(sql), tuple(params) if params else None)
                return cursor

            yield execute

    def executemany(self, sql: str, rows: list[tuple]) -> None:
        with self.lock, self.conn.transaction(), self.conn.cursor() as cursor:
            cursor.executemany(POSTGRES.sql(sql), rows)

    def insert_rows(self, table: str, columns: tuple[str, ...], rows: Iterable[tuple]) -> None:
        """New rows in one transaction, as one COPY: one statement, so the statement triggers (schema v9)
        update each of episode_counts' rows once, not once per row."""
        with self.lock, self.conn.transaction(), self.conn.cursor() as cursor:
            with cursor.copy(f"COPY {table} ({', '.join(columns)}) FROM STDIN") as copy:
                for r in rows:
                    copy.write_row(r)

    def read(self, sql: str, params: tuple, max_rows: int, max_bytes: int | None) -> QueryResult:
        return self.readers.execute(sql, params, max_rows, max_bytes)

    def optimize(self) -> None:
        with self.lock:  # autocommit connection: VACUUM cannot run inside a transaction
            for table in ("episodes", "tags", "reward_sketches", "reward_annotations"):
                self.conn.execute(f"VACUUM ANALYZE {table}")

    def integrity_check(self) -> bool:
        with self.lock:
            row = self.conn.execute("SELECT count(*) FROM schema_version").fetchone()
        return row is not None and row[0] >= 1

    def close(self) -> None:
        self.readers.close()
        with self.lock:
            self.conn.close()


# ---------------------------------------------------------------------------------------------
# the store


class MetadataStore:
    """The NES metadata API, the same on every backend. Thread-safe; open with `open_metadata`."""

    def __init__(self, backend, migrations: tuple[Migration, ...] = MIGRATIONS):
        self._db = backend
        try:
            self.schema_version = migrate(backend, migrations)
        except BaseException:
            backend.close()
            raise

    @property
    def dialect(self) -> Dialect:
        return self._db.dialect

    def __enter__(self) -> MetadataStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- episodes

    def record_episode(self, row: EpisodeRow) -> bool:
        """Insert `row` durably; True if it was written.

        False, and nothing changes, if a row with a file exists for the episode already (complete, or an
        actor's aborted end): the first episode stored under an id stands. An existing row without a
        file (a start recorded when its episode went quiet) is replaced; its tags, sketches and
        annotations are kept.
        """
        columns = ", ".join(EPISODE_COLUMNS)
        updates = ", ".join(f"{c} = excluded.{c}" for c in EPISODE_COLUMNS[1:])
        sql = (f"INSERT INTO episodes ({columns}) VALUES ({', '.join('?' * len(EPISODE_COLUMNS))}) "
               f"ON CONFLICT (episode_id) DO UPDATE SET {updates} WHERE episodes.file_path = '' RETURNING episode_id")
        with self._db.transaction() as ex:
            return ex(sql, astuple(row)).fetchone() is not None

    def record_episodes(self, rows: Iterable[EpisodeRow]) -> None:
        """Bulk insert of new episodes in one transaction (imports, benchmarks); any existing id is an error.

        On PostgreSQL one COPY; episode_counts are exact afterwards on both backends."""
        rows = list(rows)
        # Rows that name no storage leave storage_id to its default, so stores before schema v8 take them too.
        columns = EPISODE_COLUMNS if any(r.storage_id for r in rows) else EPISODE_COLUMNS[:-1]
        self._db.insert_rows("episodes", columns, (_EPISODE_VALUES(r)[:len(columns)] for r in rows))

    def get_episode(self, episode_id: str) -> EpisodeRow | None:
        with self._db.reading() as ex:
            row = ex(f"SELECT {', '.join(EPISODE_COLUMNS)} FROM episodes WHERE episode_id = ?", (episode_id,)).fetchone()
        return EpisodeRow(*row) if row else None

    def has_complete_episode(self, episode_id: str) -> bool:
        with self._db.reading() as ex:
            row = ex("SELECT complete FROM episodes WHERE episode_id = ?", (episode_id,)).fetchone()
        return bool(row and row[0])

    def count_episodes(self, where_sql: str = "", params: tuple = ()) -> int:
        """Episodes matching `where_sql` (a read-only SQL condition with `?` markers; empty: all)."""
        sql = "SELECT count(*) FROM episodes" + (f" WHERE {where_sql}" if where_sql.strip() else "")
        return int(self.query(sql, params).rows[0][0])

    # -- tags

    def _require_episode(self, ex: Execute, episode_id: str) -> None:
        if ex("SELECT 1 FROM episodes WHERE episode_id = ?", (episode_id,)).fetchone() is None:
            raise UnknownEpisodeError(f"no episode {episode_id!r} in the store")

    def _tag_insert_sql(self) -> str:
        """One tags row from its episode's row (params: tag, created_time_ns, episode_id), with the
        episode's summary columns from schema v10 on (the trigger would fill them, at a second write).
        On PostgreSQL the episode's row is read FOR SHARE: under READ COMMITTED a plain read would copy the
        last committed summary while another transaction replaces it, and that one's trigger cannot see this
        uncommitted tags row, so the copy would stay stale; locked, the read waits for the replacement and
        copies it, and a later replacement waits for this tag's commit (tests/test_nes_scale.py)."""
        summary = ", ".join(TAG_SUMMARY) if self.schema_version >= TAG_SUMMARY_VERSION else ""
        lock = " FOR SHARE" if summary and self.dialect.name == "postgresql" else ""
        return (f"INSERT INTO tags (episode_id, tag, created_time_ns{', ' + summary if summary else ''}) "
                f"SELECT episode_id, ?, ?{', ' + summary if summary else ''} FROM episodes WHERE episode_id = ?{lock} "
                "ON CONFLICT (episode_id, tag) DO NOTHING")

    def add_tag(self, episode_id: str, tag: str) -> bool:
        """Label an episode; False if it had the tag already."""
        tag = _check_tag(tag)
        with self._db.transaction() as ex:
            self._require_episode(ex, episode_id)
            cursor = ex(self._tag_insert_sql() + " RETURNING tag", (tag, time.time_ns(), episode_id))
            return cursor.fetchone() is not None

    def tag_episodes(self, episode_ids: Iterable[str], tag: str) -> None:
        """Give many episodes one tag in one transaction (e.g. a query's result); unknown ids are skipped."""
        tag = _check_tag(tag)
        now = time.time_ns()
        self._db.executemany(self._tag_insert_sql(), [(tag, now, eid) for eid in episode_ids])

    def remove_tag(self, episode_id: str, tag: str) -> bool:
        """False if the episode did not have the tag."""
        with self._db.transaction() as ex:
            self._require_episode(ex, episode_id)
            return ex("DELETE FROM tags WHERE episode_id = ? AND tag = ? RETURNING tag", (episode_id, tag)).fetchone() is not None

    def tags(self, episode_id: str) -> list[str]:
        with self._db.reading() as ex:
            self._require_episode(ex, episode_id)
            return [r[0] for r in ex("SELECT tag FROM tags WHERE episode_id = ? ORDER BY tag", (episode_id,)).fetchall()]

    # -- reward sketches, models, annotations

    def add_sketch(self, episode_id: str, annotator: str, task: str, values: np.ndarray,
                   writer_role: str = "unverified") -> int:
        """Store one person's per-step reward sketch (values in [0, 1]); returns its id.

        `writer_role` (here and in the other add_ methods): the role that signed the request (schema v6)."""
        blob = _pack(values, "sketch values", unit_interval=True)
        with self._db.transaction() as ex:
            self._require_episode(ex, episode_id)
            cursor = ex("INSERT INTO reward_sketches (episode_id, annotator, task, step_values, created_time_ns, "
                        "writer_role) VALUES (?, ?, ?, ?, ?, ?) RETURNING id",
                        (episode_id, annotator, task, blob, time.time_ns(), writer_role))
            return int(cursor.fetchone()[0])

    def add_sketch_once(self, episode_id: str, annotator: str, task: str, values: np.ndarray,
                        writer_role: str = "unverified") -> int | None:
        """`add_sketch`, unless the annotator's sketches of the episode hold these values already (a
        resubmission): then None. Check and insert are one transaction serialised against every other
        writer's, so two storage services recording one sketch at once store it once."""
        blob = _pack(values, "sketch values", unit_interval=True)
        with self._db.transaction(exclusive=True) as ex:
            self._require_episode(ex, episode_id)
            earlier = ex("SELECT step_values FROM reward_sketches WHERE episode_id = ? AND annotator = ?",
                         (episode_id, annotator)).fetchall()
            if any(bytes(r[0]) == blob for r in earlier):
                return None
            cursor = ex("INSERT INTO reward_sketches (episode_id, annotator, task, step_values, created_time_ns, "
                        "writer_role) VALUES (?, ?, ?, ?, ?, ?) RETURNING id",
                        (episode_id, annotator, task, blob, time.time_ns(), writer_role))
            return int(cursor.fetchone()[0])

    def sketches(self, episode_id: str) -> list[SketchRow]:
        with self._db.reading() as ex:
            rows = ex("SELECT id, episode_id, annotator, task, step_values, created_time_ns FROM reward_sketches "
                      "WHERE episode_id = ? ORDER BY id", (episode_id,)).fetchall()
        return [SketchRow(r[0], r[1], r[2], r[3], unpack_values(r[4]), r[5]) for r in rows]

    def add_reward_model(self, task: str, version: int, num_sketches: int, metrics: dict,
                         writer_role: str = "unverified") -> bool:
        """Register a trained reward model; False (nothing changes) if (task, version) exists."""
        metrics_json = json.dumps(metrics, sort_keys=True, allow_nan=False)
        with self._db.transaction() as ex:
            cursor = ex("INSERT INTO reward_models (task, version, num_sketches, metrics_json, created_time_ns, "
                        "writer_role) VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (task, version) DO NOTHING RETURNING version",
                        (task, int(version), int(num_sketches), metrics_json, time.time_ns(), writer_role))
            return cursor.fetchone() is not None

    def latest_reward_model(self, task: str) -> RewardModelRow | None:
        with self._db.reading() as ex:
            r = ex("SELECT task, version, num_sketches, metrics_json, created_time_ns FROM reward_models "
                   "WHERE task = ? ORDER BY version DESC LIMIT 1", (task,)).fetchone()
        return RewardModelRow(r[0], int(r[1]), int(r[2]), json.loads(r[3]), int(r[4])) if r else None

    def add_annotation(self, episode_id: str, task: str, version: int, values: np.ndarray,
                       writer_role: str = "unverified") -> bool:
        """Store a reward model's per-step rewards for an episode; False if that version annotated it already."""
        blob = _pack(values, "annotation values", unit_interval=False)
        with self._db.transaction() as ex:
            self._require_episode(ex, episode_id)
            if ex("SELECT 1 FROM reward_models WHERE task = ? AND version = ?", (task, int(version))).fetchone() is None:
                raise MetadataError(f"no reward model {task!r} version {version} in the store")
            cursor = ex("INSERT INTO reward_annotations (episode_id, task, version, step_values, created_time_ns, "
                        "max_value, final_value, mean_value, writer_role) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) "
                        "ON CONFLICT (episode_id, task, version) DO NOTHING RETURNING version",
                        (episode_id, task, int(version), blob, time.time_ns(), *value_summary(blob), writer_role))
            return cursor.fetchone() is not None

    def annotation(self, episode_id: str, task: str, version: int) -> np.ndarray | None:
        with self._db.reading() as ex:
            r = ex("SELECT step_values FROM reward_annotations WHERE episode_id = ? AND task = ? AND version = ?",
                   (episode_id, task, int(version))).fetchone()
        return unpack_values(r[0]) if r else None

    def unannotated_episodes(self, task: str, version: int, limit: int = 1000) -> list[str]:
        """Complete episodes that reward model (task, version) has not annotated yet, oldest first."""
        with self._db.reading() as ex:
            rows = ex("SELECT e.episode_id FROM episodes e WHERE e.complete AND NOT EXISTS ("
                      "SELECT 1 FROM reward_annotations a WHERE a.episode_id = e.episode_id AND a.task = ? AND a.version = ?) "
                      "ORDER BY e.start_time_ns, e.episode_id LIMIT ?", (task, int(version), int(limit))).fetchall()
        return [r[0] for r in rows]

    # -- policies

    def add_policy(self, name: str, version: int, learner_step: int, sha256: str, writer_role: str = "unverified") -> bool:
        """Register a policy version; False if it is registered already with the same hash, error if another."""
        with self._db.transaction() as ex:
            cursor = ex("INSERT INTO policies (name, version, learner_step, sha256, created_time_ns, writer_role) "
                        "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (name, version) DO NOTHING RETURNING version",
                        (name, int(version), int(learner_step), sha256, time.time_ns(), writer_role))
            if cursor.fetchone() is not None:
                return True
            existing = ex("SELECT sha256 FROM policies WHERE name = ? AND version = ?", (name, int(version))).fetchone()[0]
        if existing != sha256:
            raise MetadataError(f"policy {name!r} version {version} is registered with another sha256 ({existing})")
        return False

    def latest_policy(self, name: str) -> PolicyRow | None:
        with self._db.reading() as ex:
            r = ex("SELECT name, version, learner_step, sha256, created_time_ns FROM policies WHERE name = ? "
                   "ORDER BY version DESC LIMIT 1", (name,)).fetchone()
        return PolicyRow(r[0], int(r[1]), int(r[2]), r[3], int(r[4])) if r else None

    # -- the storage services sharing this database

    def register_storage(self, row: StorageRow, conflict: Callable[[StorageRow, StorageRow], str | None],
                         takes_over: Callable[[StorageRow], bool] = lambda other: False) -> list[StorageRow]:
        """Record `row` (replacing this storage's earlier registration) unless it conflicts with another's.

        `takes_over(other)` says whether `row` is `other` under a new id (e.g. the same host and data
        directory, the old id not running): then `other`'s episode rows pass to `row.storage_id` and its
        registration goes. `conflict(row, other)` says why `row` cannot stand beside each remaining
        `other` (e.g. their actor shares overlap) or None. Both run inside one transaction serialised
        against every other opener (as migrations are), so two services starting at once cannot both
        pass. Raises StorageConflict with the first reason; returns the other registrations.
        """
        with self._db.transaction(exclusive=True) as ex:
            others = [StorageRow(r[0], r[1], tuple(json.loads(r[2])), r[3], r[4], int(r[5])) for r in ex(
                "SELECT storage_id, namespace, actors, host, data_dir, registered_time_ns FROM storages "
                "WHERE storage_id <> ? ORDER BY storage_id", (row.storage_id,)).fetchall()]
            for old in [o for o in others if takes_over(o)]:
                ex("UPDATE episodes SET storage_id = ? WHERE storage_id = ?", (row.storage_id, old.storage_id))
                ex("DELETE FROM storages WHERE storage_id = ?", (old.storage_id,))
                others.remove(old)
            for other in others:
                reason = conflict(row, other)
                if reason:
                    raise StorageConflict(reason)
            ex("INSERT INTO storages (storage_id, namespace, actors, host, data_dir, registered_time_ns) "
               "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (storage_id) DO UPDATE SET namespace = excluded.namespace, "
               "actors = excluded.actors, host = excluded.host, data_dir = excluded.data_dir, "
               "registered_time_ns = excluded.registered_time_ns",
               (row.storage_id, row.namespace, json.dumps(list(row.actors)), row.host, row.data_dir,
                row.registered_time_ns))
        return others

    # -- queries and upkeep

    def query(self, sql: str, params: tuple = (), max_rows: int = 10_000, max_bytes: int | None = None) -> QueryResult:
        """Run one read-only statement (`?` markers); at most `max_rows` rows come back, and with
        `max_bytes`, rows of about that many bytes as JSON at most (`truncated` says if any were cut).

        Concurrent calls run concurrently, each on its own read-only connection (up to `query_readers`).
        Raises ReadOnlyViolation for anything that would write, QueryError for bad SQL or when every
        reader stays busy, QueryTimeout.
        """
        if max_rows < 0 or (max_bytes is not None and max_bytes < 1):
            raise ValueError("max_rows must be >= 0 and max_bytes >= 1")
        return self._db.read(check_query(sql), tuple(params), max_rows, max_bytes)

    def query_pages(self, sql: str, params: tuple = (), *, after: object, key_column: int = 0,
                    max_rows: int = 10_000, max_bytes: int | None = None) -> Iterator[QueryResult]:
        """A slice larger than one result, page by page (keyset paging: `readonly.pages`); `sql` ends
        `... AND key > ? ORDER BY key LIMIT n` and `after` is below every key."""
        return pages(self.query, sql, params, after=after, key_column=key_column, max_rows=max_rows, max_bytes=max_bytes)

    def integrity_check(self) -> bool:
        return self._db.integrity_check()

    def optimize(self) -> None:
        """Refresh the planner's statistics (after a bulk load; SQLite ANALYZE, PostgreSQL VACUUM ANALYZE)."""
        self._db.optimize()

    def close(self) -> None:
        self._db.close()


def _check_tag(tag: str) -> str:
    if not isinstance(tag, str) or not tag.strip() or len(tag) > 256 or tag != tag.strip():
        raise ValueError(f"a tag is 1-256 characters without surrounding whitespace, got {tag!r}")
    return tag


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{Path(path).resolve()}"


def open_metadata(
    url: str | None, data_dir: Path, *, query_url: str | None = None, query_timeout_s: float = 10.0,
    query_readers: int = 4, reader_wait_s: float | None = None, busy_timeout_ms: int = 5000,
    migrations: tuple[Migration, ...] = MIGRATIONS,
) -> MetadataStore:
    """Open (creating and migrating as needed) the metadata store.

    url: None for SQLite at `<data_dir>/nes.sqlite3`; `sqlite:///abs/path`; or `postgresql://...`
    (a `?options=-csearch_path%3Dname` parameter picks the schema). query_url: PostgreSQL only, an
    optional URL of a SELECT-only role for `query()`. query_readers: read-only connections, so that
    many queries run at once (each within query_timeout_s); one more waits up to reader_wait_s
    (default query_timeout_s) for a free one, then fails "busy".
    """
    wait_s = query_timeout_s if reader_wait_s is None else reader_wait_s
    pool = dict(query_timeout_s=query_timeout_s, readers=query_readers, reader_wait_s=wait_s)
    if url is None:
        url = sqlite_url(Path(data_dir) / SQLITE_FILENAME)
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if not path.is_absolute():
            path = Path("/") / path  # sqlite:///abs/path names /abs/path
        return MetadataStore(_SqliteBackend(path, busy_timeout_ms=busy_timeout_ms, **pool), migrations)
    if url.startswith(("postgresql://", "postgres://")):
        return MetadataStore(_PostgresBackend(url, query_url=query_url, **pool), migrations)
    raise MetadataError(f"unsupported metadata URL {url!r}: use sqlite:///ABSOLUTE/PATH or postgresql://...")


def with_search_path(url: str, schema: str) -> str:
    """`url` (postgresql://...) with its sessions' search_path set to `schema` (tests, benchmarks)."""
    sep = "&" if "?" in url else "?"
    return f"{url}{sep}options={quote(f'-csearch_path={schema}')}"

