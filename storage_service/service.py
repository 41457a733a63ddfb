"""The storage service: makes every episode durable, once, and says so.

For each episode: all of its messages arrive (strictly decoded, checked against their key and their
episode's start) -> the MCAP file is written under a temporary name, fsynced, renamed -> its metadata
row is committed -> the Ack goes out. A crash anywhere before the Ack loses nothing the actor still
needs to resend. An id, once stored with a file, is never overwritten: a resend of the same messages
(the same `content_sha256`) earns a `duplicate` Ack, a different episode under that id a `rejected`
Ack naming the conflict.

    with open_session(config.bus) as session:
        StorageService(config, session, open_metadata(config.db_url, config.data_dir)).run(stop)
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import queue
import signal
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import zenoh

from storage_service.assembler import EpisodeAssembler, EpisodeRejected, Partial, ReadyEpisode
from storage_service.batch_server import BatchServer
from storage_service.config import StorageConfig
from storage_service.metadata import EpisodeRow, MetadataStore, StorageConflict, StorageRow, open_metadata
from storage_service.sampler import EpisodeUnavailable
from wire import codec
from wire.access import roles_allowed
from wire.bus import attachment_bytes, put_data, sender_of
from wire.episode_file import EpisodeData, EpisodeFileWriter
from wire.errors import WireError
from wire.keys import Keys
from wire.nes import NesClient, NesError, encode_query_reply
from wire.messages import (
    EPISODE_ID_RE,
    Ack,
    AckStatus,
    EpisodeEnd,
    EpisodeStart,
    Error,
    PolicyWeights,
    RewardAnnotation,
    RewardModelRecord,
    RewardSketch,
    StepBatch,
)
from wire.signing import Sender
from wire.telemetry import Telemetry

log = logging.getLogger(__name__)

PART_TYPES = {"start": EpisodeStart, "steps": StepBatch, "end": EpisodeEnd}
MAX_QUERY_ROWS = 100_000
EPISODE_WRITERS = roles_allowed("episodes")  # the signers storage takes episode data from (with certificates)
RECORD_WRITERS = roles_allowed("nes-record")  # and NES records from
RECENT_IDS = 4096  # episode ids known stored (with their content digests), to answer resends without a query
SAME_ID_WAIT_S = 5.0  # how long a storage waits for another process's token of its own id to go (a restart)
REMOTE_FETCH_TIMEOUT_S = 10.0  # a batch's episode fetched from the storage holding it


def episode_path(episodes_dir: Path, episode_id: str) -> Path:
    """Where an episode's file lives: sharded by the id's first two hex digits."""
    return episodes_dir / episode_id[:2] / f"{episode_id}.mcap"


def remove_temporary_files(episodes_dir: Path) -> int:
    """Delete files a crash left half-written (never visible as episodes)."""
    removed = 0
    for tmp in episodes_dir.glob("*/*.tmp"):
        tmp.unlink(missing_ok=True)
        removed += 1
    return removed


def open_store(config: StorageConfig) -> MetadataStore:
    """The metadata store as `config` says: enough read-only connections for every query thread."""
    return open_metadata(config.db_url, config.data_dir, query_timeout_s=config.query_timeout_s,
                         query_readers=config.query_threads + 1)


class Inbox:
    """Messages from Zenoh's threads to the ingest loop, bounded by count and by bytes.

    A put that would exceed either waits (back-pressure reaches the publishers through BLOCK); one
    message is always admitted to an empty inbox, so a message of any accepted size gets through.
    """

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items, self.max_bytes = max_items, max_bytes
        self._items: collections.deque[tuple] = collections.deque()  # (key, payload, *extra)
        self.nbytes = 0
        self._changed = threading.Condition()

    def put(self, key: str, payload: bytes, *extra) -> None:
        """`extra`: what travels with the message (its attachment), handed out after key and payload."""
        with self._changed:
            while self._items and (len(self._items) >= self.max_items or self.nbytes + len(payload) > self.max_bytes):
                self._changed.wait()
            self._items.append((key, payload, *extra))
            self.nbytes += len(payload)
            self._changed.notify_all()

    def get(self, timeout_s: float) -> tuple | None:
        with self._changed:
            if not self._changed.wait_for(lambda: self._items, timeout=timeout_s):
                return None
            item = self._items.popleft()
            self.nbytes -= len(item[1])
            self._changed.notify_all()
            return item

    def __len__(self) -> int:
        return len(self._items)


def share_conflict(mine: StorageRow, other: StorageRow, running: bool = False) -> str | None:
    """Why storage `mine` cannot share a database with `other` (or, `running`, a bus), or None: one database
    holds one namespace's store, and no actor id may fall in both storages' shares (its episodes would be
    stored twice)."""
    retire = (f"or stop {other.storage_id} first" if running else
              f"if {other.storage_id} is retired for good, move its files and rows first, then "
              f"DELETE FROM storages WHERE storage_id = '{other.storage_id}'")
    where = (f"running in this namespace, from {other.host}:{other.data_dir}" if running else
             f"registered in this database from {other.host}:{other.data_dir}")
    if other.namespace != mine.namespace:
        return (f"storage {other.storage_id} ({where}) serves namespace {other.namespace!r}, not {mine.namespace!r}: "
                f"one database or PostgreSQL schema holds one namespace's store; give this one its own ({retire})")
    keys = Keys(mine.namespace)
    for a in mine.actors:
        for b in other.actors:
            if zenoh.KeyExpr(keys.episodes_of(a)).intersects(zenoh.KeyExpr(keys.episodes_of(b))):
                return (f"storage {mine.storage_id}'s share --actors {','.join(mine.actors)} overlaps storage "
                        f"{other.storage_id}'s --actors {','.join(other.actors)} ({where}): an actor id that "
                        f"{a!r} and {b!r} both match would have its episodes stored by both; give every storage a "
                        f"disjoint share ({retire})")
    return None


class StoragePeers:
    """The storage services alive in this namespace, from their liveliness tokens (this one included).

    The rows are shared, so one answer is the whole answer: the storage with the smallest id answers
    nes/query, nes/record and nes/batches (`answers_queries`), and the others stay silent. A fetch is
    answered by the storage holding the file (`alive` says whether an owner is there to answer).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, own_id: str) -> None:
        self.own_id = own_id
        self._prefix = f"{keys.prefix}/alive/storage/"
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(f"{self._prefix}*", self._on_token, history=True)
        for reply in session.liveliness().get(f"{self._prefix}*", timeout=2.0):
            if reply.ok is not None:
                self._change(str(reply.ok.key_expr), True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        self._change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _change(self, key: str, alive: bool) -> None:
        name = key[len(self._prefix):] if key.startswith(self._prefix) else ""
        if name:
            with self._lock:
                (self._alive.add if alive else self._alive.discard)(name)

    def others(self) -> set[str]:
        """The ids of the other storages alive now (another process holding this one's id among them)."""
        with self._lock:
            return set(self._alive) - {self.own_id}

    def same_id_alive(self) -> bool:
        """Whether another process holds this storage's id (before this one declares its own token)."""
        with self._lock:
            return self.own_id in self._alive

    def alive(self, storage_id: str) -> bool:
        with self._lock:
            return storage_id == self.own_id or storage_id in self._alive

    def answers_queries(self) -> bool:
        with self._lock:
            return all(self.own_id <= other for other in self._alive)

    def close(self) -> None:
        self._sub.undeclare()


class StorageService:
    def __init__(self, config: StorageConfig, session: zenoh.Session, metadata: MetadataStore,
                 telemetry: Telemetry | None = None) -> None:
        self.config = config
        self.telemetry = telemetry or Telemetry.from_env(config.storage_id)  # live view (docs/RERUN.md)
        self.session = session
        self.metadata = metadata
        self.keys = Keys(config.bus.namespace)
        self.assembler = EpisodeAssembler(limits=config.partial_limits)
        self.stats: collections.Counter[str] = collections.Counter()
        self._stats_lock = threading.Lock()
        self.rejections: collections.Counter[str] = collections.Counter()
        self._recent: collections.OrderedDict[str, str | None] = collections.OrderedDict()  # id -> content_sha256
        self._record_lock = threading.Lock()
        self._sketch_ids: set[str] = set()
        self._inbox = Inbox(config.queue_size, config.inbox_bytes)
        kill_at = os.environ.get("FLYWHEEL_STORAGE_KILL_AT")
        self._kill_at = (kill_at.split(":")[0], int(kill_at.split(":")[1])) if kill_at else None
        self._fault_hits = 0
        self.peers = StoragePeers(session, self.keys, config.storage_id)
        self._register()  # refused (StorageConflict) before anything else starts
        config.episodes_dir.mkdir(parents=True, exist_ok=True)
        removed = remove_temporary_files(config.episodes_dir)
        if removed:
            log.warning("storage: removed %d half-written files left by a crash", removed)
        # Ready episodes are made durable on a second thread, so receiving the next episode overlaps
        # with compressing and fsyncing this one. Bounded: when it is full, ingest waits.
        self._commits: queue.Queue[tuple[str, ReadyEpisode] | None] = queue.Queue(maxsize=2 * config.commit_threads)
        self._in_commit: set[str] = set()  # handed to a commit thread, not yet recorded
        self._committers = [threading.Thread(target=self._commit_loop, name=f"storage-commit-{i}", daemon=True)
                            for i in range(config.commit_threads)]
        for t in self._committers:
            t.start()
        self._query_workers = ThreadPoolExecutor(config.query_threads, thread_name_prefix="storage-query")
        self._query_backlog = 5 * config.query_threads  # running + waiting; beyond, a query is refused "busy"
        self._query_slots = threading.BoundedSemaphore(self._query_backlog)
        # Its share of the actors' episode keys, and only that: the hub routes each episode to one storage.
        self._subs = [session.declare_subscriber(self.keys.episodes_of(p), self._on_sample) for p in config.actors]
        self._status = session.declare_queryable(self.keys.status("storage", config.storage_id), self._on_status)
        self._nes_query = session.declare_queryable(self.keys.nes_query(), self._on_nes_query)
        self._nes_episode = session.declare_queryable(self.keys.nes_episode(), self._on_nes_episode)
        self._nes_record = session.declare_queryable(self.keys.nes_record(), self._on_nes_record)
        self.batches = BatchServer(session, self.keys, metadata, config.data_dir,  # fixed-ratio training batches
                                   storage_id=config.storage_id, answers=self.peers.answers_queries,
                                   fetch=self._fetch_remote)
        # Declared last: actors resend unacknowledged episodes when they see this token.
        self._token = session.liveliness().declare_token(self.keys.alive("storage", config.storage_id))

    def _register(self) -> None:
        """Refuse to start beside another process of this id, or beside a storage (registered in the
        metadata, running or not) whose share of the actors overlaps this one's; then record this one."""
        config, keys = self.config, self.keys
        for i, a in enumerate(config.actors):
            for b in config.actors[i + 1:]:
                if zenoh.KeyExpr(keys.episodes_of(a)).intersects(zenoh.KeyExpr(keys.episodes_of(b))):
                    raise StorageConflict(f"--actors {a!r} and {b!r} overlap: an actor both match would be "
                                          "received twice; give patterns that match disjoint actor ids")
        deadline = time.monotonic() + SAME_ID_WAIT_S  # a restarted storage's old session may linger a moment
        while self.peers.same_id_alive():
            if time.monotonic() > deadline:
                raise StorageConflict(f"a storage with id {config.storage_id!r} is already running in namespace "
                                      f"{config.bus.namespace!r}; give each storage its own --storage-id")
            time.sleep(0.1)
        row = StorageRow(config.storage_id, config.bus.namespace, config.actors, socket.gethostname(),
                         str(config.data_dir.resolve()), time.time_ns())
        for other in self._running_storages():  # whatever database they use (a wrong --db is caught here)
            reason = share_conflict(row, other, running=True)
            if reason:
                raise StorageConflict(reason)
        others = self.metadata.register_storage(row, share_conflict, lambda other: (  # this storage, renamed
            (other.host, other.data_dir) == (row.host, row.data_dir) and not self.peers.alive(other.storage_id)))
        if others:
            log.info("storage %s: shares this database with %s; ingests actors %s", config.storage_id,
                     ", ".join(o.storage_id for o in others), ",".join(config.actors))

    def _running_storages(self) -> list[StorageRow]:
        """The other storages running in this namespace, with their shares, from their status queryables (a
        storage from before shares reports none: it ingests every actor)."""
        running = []
        for other in sorted(self.peers.others()):
            for reply in self.session.get(self.keys.status("storage", other), timeout=5.0):
                if reply.ok is not None:
                    status = json.loads(reply.ok.payload.to_bytes())
                    running.append(StorageRow(other, self.config.bus.namespace, tuple(status.get("actors", ["*"])),
                                              status.get("host", "?"), status.get("data_dir", "?"), 0))
        return running

    def _owns_file(self, row: EpisodeRow) -> bool:
        """Whether this storage holds the row's file: its own, or one stored before schema v8 found here."""
        if row.storage_id == self.config.storage_id:
            return True
        return row.storage_id == "" and (self.config.data_dir / row.file_path).is_file()

    def _fetch_remote(self, row: EpisodeRow) -> EpisodeData:
        """A batch's episode whose file another storage holds, fetched from it over the bus (docs/CLUSTER.md).
        Raises EpisodeUnavailable while that storage is not running or does not answer."""
        if row.storage_id and not self.peers.alive(row.storage_id):
            raise EpisodeUnavailable(f"its file is held by storage {row.storage_id}, which is not running")
        if not row.storage_id and not self.peers.others():
            raise FileNotFoundError(f"no data file {row.file_path} in this store")
        try:
            data = NesClient(self.session, self.keys, timeout_s=REMOTE_FETCH_TIMEOUT_S).fetch_episode(row.episode_id)
        except NesError as e:
            if str(e).startswith("no storage answered"):
                raise EpisodeUnavailable(str(e)) from None
            raise
        self._count("episodes_fetched_for_batches")
        return data

    # --- Zenoh threads -------------------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Blocks when the inbox is full: back-pressure reaches the publishers through BLOCK.
        self._inbox.put(str(sample.key_expr), sample.payload.to_bytes(), attachment_bytes(sample))

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status("storage", self.config.storage_id), json.dumps(self.status()).encode())  # its own key: who answers a wildcard

    def _on_nes_query(self, query: zenoh.Query) -> None:
        # Zenoh runs a link's callbacks one at a time: answering here would make every query (and the
        # rest of that link's traffic) wait behind a slow one. A worker answers; the query stays open.
        if not self.peers.answers_queries():
            return  # another storage sharing these rows answers (StoragePeers)
        if not self._query_slots.acquire(blocking=False):
            self._count("queries_refused")
            query.reply_err(f"busy: {self._query_backlog} queries running or waiting; try again".encode())
            query.drop()
            return
        try:
            self._query_workers.submit(self._answer_query, query)
        except RuntimeError:  # shutting down
            self._query_slots.release()
            query.reply_err(b"storage is stopping")
            query.drop()

    def _answer_query(self, query: zenoh.Query) -> None:
        """Read-only SQL for remote tools: JSON {"sql", "params", "max_rows", "max_bytes"} in,
        {"columns", "rows", "truncated"} of at most max_reply_bytes out (docs/PROTOCOL.md)."""
        self._count("queries_running")
        try:
            request = json.loads(query.payload.to_bytes()) if query.payload is not None else None
            if not isinstance(request, dict) or not isinstance(request.get("sql"), str):
                raise ValueError('the query payload must be JSON {"sql": "...", "params": [...]}')
            params = request.get("params", [])
            max_rows = request.get("max_rows", 10_000)
            max_bytes = request.get("max_bytes", self.config.max_reply_bytes)
            if not isinstance(params, list) or not isinstance(max_rows, int) or not 1 <= max_rows <= MAX_QUERY_ROWS:
                raise ValueError(f"params must be a list and max_rows an integer in [1, {MAX_QUERY_ROWS}]")
            if type(max_bytes) is not int or max_bytes < 1:
                raise ValueError(f"max_bytes must be a positive integer (storage caps it at {self.config.max_reply_bytes})")
            max_bytes = min(max_bytes, self.config.max_reply_bytes)
            result = self.metadata.query(request["sql"], params, max_rows=max_rows, max_bytes=max_bytes)
            reply, truncated = encode_query_reply(result.columns, result.rows, result.truncated, max_bytes)
            self._count("queries_truncated" if truncated else "queries_answered")
            query.reply(query.key_expr, reply)
        except Exception as e:  # every failure becomes the reply, never a dead queryable
            self._count("queries_refused", 1)
            query.reply_err(f"{type(e).__name__}: {e}"[:4096].encode())
        finally:
            self._count("queries_running", -1)
            self._query_slots.release()
            query.drop()  # the reply is final: the querier's get ends now

    def _count(self, name: str, n: int = 1) -> None:
        with self._stats_lock:  # counted from the ingest thread, the commit thread and Zenoh's
            self.stats[name] += n

    def _on_nes_episode(self, query: zenoh.Query) -> None:
        """An episode's MCAP file for remote readers: payload = the episode id."""
        try:
            episode_id = query.payload.to_string() if query.payload is not None else ""
            if not EPISODE_ID_RE.match(episode_id):
                raise ValueError(f"payload must be an episode id, got {episode_id[:80]!r}")
            row = self.metadata.get_episode(episode_id)
            if row is None or not row.file_path:
                raise FileNotFoundError(f"episode {episode_id} has no data file in this store")
            if not self._owns_file(row):  # another storage holds it: that one answers
                if row.storage_id and not self.peers.alive(row.storage_id):
                    raise FileNotFoundError(f"episode {episode_id} is held by storage {row.storage_id}, which is "
                                            "not running (its file is in that storage's data directory)")
                if row.storage_id or self.peers.others():
                    return
            query.reply(query.key_expr, (self.config.data_dir / row.file_path).read_bytes())
        except Exception as e:
            self._count("queries_refused")
            query.reply_err(f"{type(e).__name__}: {e}".encode())

    def _on_nes_record(self, query: zenoh.Query) -> None:
        """Store a RewardSketch, RewardModelRecord, RewardAnnotation or PolicyWeights; reply {"status": ...}."""
        if not self.peers.answers_queries():
            return  # another storage sharing these rows records it (StoragePeers)
        try:
            if query.payload is None:
                raise WireError("message", "empty request")
            payload = query.payload.to_bytes()
            writer = self._writer(str(query.key_expr), payload, attachment_bytes(query), RECORD_WRITERS, "NES records").role
            msg = codec.decode(payload, max_bytes=self.config.bus.max_message_bytes)
            if isinstance(msg, RewardSketch):
                stored = self._record_sketch(msg, writer)
            elif isinstance(msg, RewardModelRecord):
                stored = self.metadata.add_reward_model(msg.task, msg.version, msg.num_sketches, json.loads(msg.metrics_json),
                                                        writer_role=writer)
            elif isinstance(msg, PolicyWeights):  # the policies table: name, version, step, hash (not the bytes)
                stored = self.metadata.add_policy(msg.name, msg.version, msg.learner_step, msg.sha256, writer_role=writer)
            elif isinstance(msg, RewardAnnotation):
                row = self.metadata.get_episode(msg.episode_id)
                if row is not None and row.num_steps is not None and row.num_steps != len(msg.values):
                    raise WireError("values", f"{len(msg.values)} values for an episode of {row.num_steps} steps")
                stored = self.metadata.add_annotation(msg.episode_id, msg.task, msg.version, msg.values, writer_role=writer)
            else:
                raise WireError("header.kind", f"a {type(msg).__name__} is not a record")
            self._count(f"records_{'stored' if stored else 'duplicate'}")
            query.reply(query.key_expr, json.dumps({"status": "stored" if stored else "duplicate"}).encode())
        except Exception as e:  # bad input or an unknown episode: the reason goes back, the service goes on
            self._count("records_refused")
            query.reply_err(f"{type(e).__name__}: {e}".encode())

    def _writer(self, key: str, payload: bytes, attachment: bytes | None, allowed: tuple[str, ...], what: str) -> Sender:
        """Who signed a message (UNVERIFIED without certificates); WireError("sender") unless a role in `allowed`."""
        sender = sender_of(self.session, key, payload, attachment)
        if isinstance(sender, str):
            raise WireError("sender", f"{what} are taken only signed by {', '.join(allowed)}: {sender}")
        if sender.certificate_sha256 and sender.role not in allowed:
            raise WireError("sender", f"{what} are taken only signed by {', '.join(allowed)}, not {sender.role}")
        return sender

    def _record_sketch(self, sketch: RewardSketch, writer_role: str) -> bool:
        with self._record_lock:  # check-then-insert must not interleave for one sketch id
            if sketch.sketch_id in self._sketch_ids:
                return False
            row = self.metadata.get_episode(sketch.episode_id)
            if row is not None and row.num_steps is not None and row.num_steps != len(sketch.values):
                raise WireError("values", f"{len(sketch.values)} values for an episode of {row.num_steps} steps")
            # None: a resubmission after a lost reply (ids are not stored; the values are), here or through
            # another storage sharing the database (the check is the database's, in one transaction)
            stored = self.metadata.add_sketch_once(sketch.episode_id, sketch.annotator, sketch.task, sketch.values,
                                                   writer_role) is not None
            self._sketch_ids.add(sketch.sketch_id)
            return stored

    def status(self) -> dict:
        with self._stats_lock:
            stats = dict(self.stats)
            rejections = dict(self.rejections)
        return {**stats, "storage_id": self.config.storage_id, "actors": list(self.config.actors),
                "host": socket.gethostname(), "data_dir": str(self.config.data_dir.resolve()),
                "answers_queries": self.peers.answers_queries(), "rejected_by_reason": rejections,
                "partial_episodes": len(self.assembler),
                "partial_bytes": self.assembler.nbytes, "inbox": len(self._inbox), "inbox_bytes": self._inbox.nbytes}

    # --- the ingest loop ------------------------------------------------------------------------------
    def step(self) -> bool:
        """Handle one message (waiting at most poll_timeout_s); False if none came."""
        item = self._inbox.get(self.config.poll_timeout_s)
        if item is None:
            self.expire_stale()
            return False
        self.handle(*item)
        return True

    def run(self, stop: threading.Event) -> None:
        last_expiry = time.monotonic()
        while not stop.is_set():
            self.step()
            if time.monotonic() - last_expiry > 1.0:
                self.expire_stale()
                self.telemetry.storage_stats(self.status())
                last_expiry = time.monotonic()
        self.flush()
        self.telemetry.storage_stats(self.status())
        self.telemetry.flush()

    def flush(self) -> None:
        """Wait until every episode handed to the commit thread is durable and acknowledged."""
        self._commits.join()

    def _commit_loop(self) -> None:
        while True:
            item = self._commits.get()
            try:
                if item is None:
                    return
                actor_id, ready = item
                try:
                    self._commit(actor_id, ready)
                except Exception:  # a failed commit is never acknowledged: the actor resends it
                    log.exception("storage: could not make episode %s durable", ready.start.episode_id)
                    self._count("commit_failures")
                finally:
                    self._in_commit.discard(ready.start.episode_id)
            finally:
                self._commits.task_done()

    def _check_identity(self, sender: Sender, actor_id: str) -> None:
        """WireError("sender") unless `sender` may put episode data under `actor_id`: a process certificate
        only under its own id; a role-wide one (any process of the role holds it) unless require_identity."""
        if sender.identity and sender.identity != actor_id:
            raise WireError("sender", f"episode data under actor {actor_id} signed by {sender.role} {sender.identity}'s "
                                      "certificate: a process certificate puts only under its own id")
        if not sender.identity and self.config.require_identity:
            raise WireError("sender", f"episode data under actor {actor_id} signed by a role-wide {sender.role} "
                                      "certificate: this storage takes only process certificates (--require-identity; "
                                      f"flywheel certs --ids {sender.role}:{actor_id})")

    def handle(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """One episode message, with its Zenoh attachment (the sender's signature, wire.signing)."""
        self._count("received", 1)
        try:
            where = self.keys.parse_episode_key(key)
            sender = self._writer(key, payload, attachment, EPISODE_WRITERS, "episode messages")
            self._check_identity(sender, where.actor_id)
            msg = codec.decode(payload, max_bytes=self.config.bus.max_message_bytes)
            if not isinstance(msg, PART_TYPES[where.part]):
                raise WireError("header.kind", f"a {type(msg).__name__} on a '{where.part}' key")
            if msg.episode_id != where.episode_id:
                raise WireError("episode_id", f"message is for {msg.episode_id}, key says {where.episode_id}")
            if where.batch_index is not None and msg.batch_index != where.batch_index:
                raise WireError("batch_index", f"message says {msg.batch_index}, key says {where.batch_index}")
        except WireError as e:
            self._reject(key, e, payload)
            return
        if where.episode_id in self._in_commit:
            return  # a resend of what is being committed now: that commit sends the Ack
        try:
            ready = self.assembler.add(where.actor_id, msg, len(payload), hashlib.sha256(payload).digest(), sender)
        except EpisodeRejected as e:  # it can never be stored: the actor is told, and stops resending
            self._reject(key, e, payload, episode_id=where.episode_id)
            self._reject_episode(where.actor_id, where.episode_id, e)
            return
        except WireError as e:  # this message alone is refused; what was accepted of the episode stays
            self._reject(key, e, payload, episode_id=where.episode_id)
            return
        finally:
            for partial in self.assembler.evicted():  # made room within max_partial_bytes
                self._count("evicted_partials")
                self._expire(partial, "evicted to keep partial episodes within max_partial_bytes")
        if ready is not None and not self._answer_if_stored(where.actor_id, ready):
            self._in_commit.add(ready.start.episode_id)
            self._commits.put((where.actor_id, ready))

    def _stored_content(self, episode_id: str) -> tuple[bool, str | None]:
        """(whether the id is stored with a file, its content_sha256: None for rows from before schema v5)."""
        if episode_id in self._recent:
            return True, self._recent[episode_id]
        row = self.metadata.get_episode(episode_id)
        if row is None or not row.file_path:  # unknown, or only a start recorded when it went quiet
            return False, None
        self._remember(episode_id, row.content_sha256)
        return True, row.content_sha256

    def _answer_if_stored(self, actor_id: str, ready: ReadyEpisode) -> bool:
        """Answer a whole episode whose id is stored already; False if it is not (commit it).

        The first episode stored under an id stands. The same messages again (a resend) earn a
        `duplicate` Ack; different ones (another sender's episode, made-up data completing an aborted
        one) a `rejected` Ack naming the conflict, so the sender never deletes a copy storage lacks.
        """
        episode_id = ready.start.episode_id
        stored, content = self._stored_content(episode_id)
        if not stored:
            return False
        if content is None or content == ready.content_sha256:  # None: stored before digests, taken as a resend
            self._count("duplicates", 1)
            self._ack(actor_id, episode_id, AckStatus.DUPLICATE)
        else:
            self._count("conflicts")
            error = WireError("conflict", f"episode {episode_id} is stored already from other messages (content "
                              f"sha256 {content[:16]}..., this copy {ready.content_sha256[:16]}...); the first "
                              "stored episode stands")
            self._reject(self.keys.episode_end(actor_id, episode_id), error, b"", episode_id=episode_id)
            self._reject_episode(actor_id, episode_id, error)
        return True

    def _remember(self, episode_id: str, content_sha256: str | None) -> None:
        self._recent[episode_id] = content_sha256
        while len(self._recent) > RECENT_IDS:
            self._recent.popitem(last=False)

    def _commit(self, actor_id: str, ready: ReadyEpisode) -> None:
        """The commit protocol: file durable, then row committed, then Ack."""
        episode_id = ready.start.episode_id
        path = episode_path(self.config.episodes_dir, episode_id)
        path.parent.mkdir(exist_ok=True)
        writer = EpisodeFileWriter(path, ready.start)
        try:
            for i, batch in enumerate(ready.batches):
                writer.add_batch(batch)
                if i == 0:
                    self._fault("mid_write")
            writer.finish(ready.end)
        except WireError as e:  # inconsistent episode: nothing written
            writer.abort()
            self._reject(self.keys.episode_end(actor_id, episode_id), e, b"", episode_id=episode_id)
            self._reject_episode(actor_id, episode_id, e)
            return
        self._fault("after_file")
        row = EpisodeRow.from_messages(
            ready.start, ready.end, file_path=str(path.relative_to(self.config.data_dir)),
            file_bytes=path.stat().st_size, complete=ready.complete, stored_time_ns=time.time_ns(),
            content_sha256=ready.content_sha256, writer_role=ready.writer_role, storage_id=self.config.storage_id,
        )
        inserted = self.metadata.record_episode(row)
        self._fault("after_row")
        if not inserted:  # another writer of this database stored the id first (checked before, in ingest)
            winner = self.metadata.get_episode(episode_id)
            if winner is not None and winner.storage_id != self.config.storage_id:
                path.unlink(missing_ok=True)  # the first stored episode stands, in the other storage's files
            self._answer_if_stored(actor_id, ready)
            return
        self._remember(episode_id, ready.content_sha256)
        self._count("stored" if ready.complete else "stored_incomplete", 1)
        self._count("steps_stored", ready.end.num_steps)
        self._count("bytes_stored", row.file_bytes)
        self._ack(actor_id, episode_id, AckStatus.STORED)

    def _fault(self, point: str) -> None:
        """Test hook: FLYWHEEL_STORAGE_KILL_AT=<point>:<n> SIGKILLs this process the n-th time it
        reaches `point` (mid_write, after_file, after_row), to test the commit protocol's crash safety."""
        if self._kill_at is None or self._kill_at[0] != point:
            return
        self._fault_hits += 1
        if self._fault_hits == self._kill_at[1]:
            log.warning("storage: fault injection: SIGKILL at %s", point)
            os.kill(os.getpid(), signal.SIGKILL)

    def _ack(self, actor_id: str, episode_id: str, status: AckStatus, detail: str = "") -> None:
        ack = Ack(episode_id=episode_id, status=status, detail=detail[:4096], stored_time_ns=time.time_ns())
        put_data(self.session, self.keys.ack(actor_id, episode_id), codec.encode(ack))

    def _reject_episode(self, actor_id: str, episode_id: str, error: WireError) -> None:
        """An episode that can never be stored from these bytes: a `rejected` Ack saying why.

        Nothing of it is kept; a resend is judged afresh (and, being the same bytes, earns the same Ack).
        """
        self._count("episodes_rejected")
        log.warning("storage: %s", error)
        self._ack(actor_id, episode_id, AckStatus.REJECTED, str(error))

    def _reject(self, key: str, error: WireError, payload: bytes, episode_id: str = "") -> None:
        self._count("rejected", 1)
        with self._stats_lock:
            self.rejections[error.field] += 1
        log.warning("storage: rejected %d bytes on %s: %s", len(payload), key[:200], error)
        report = Error(code="validation", message=str(error)[:4096], field=error.field[:256], key=key[:1024],
                       episode_id=episode_id)
        put_data(self.session, self.keys.errors("storage", self.config.storage_id), codec.encode(report))

    def expire_stale(self) -> None:
        """Record partial episodes whose actor went quiet as incomplete (a later resend completes them)."""
        for partial in self.assembler.stale(self.config.incomplete_after_s):
            self._expire(partial, "went quiet")

    def _expire(self, partial: Partial, why: str) -> None:
        if partial.start is None:
            log.warning("storage: dropping %d batches of episode %s (%s): its start never arrived",
                        len(partial.batches), partial.episode_id, why)
            self._count("dropped_partials", 1)
            return
        if self._stored_content(partial.episode_id)[0]:  # part of a resend of a stored episode: nothing to record
            self._count("dropped_partials", 1)
            return
        row = EpisodeRow.from_messages(partial.start, None, file_path="", file_bytes=0, complete=False,
                                       stored_time_ns=time.time_ns(), storage_id=self.config.storage_id,
                                       writer_role=partial.sender.role if partial.sender else "unverified")
        self.metadata.record_episode(row)
        self._count("recorded_incomplete", 1)
        log.warning("storage: episode %s %s with %d batches; recorded incomplete",
                    partial.episode_id, why, len(partial.batches))

    def close(self) -> None:
        for _ in self._committers:
            self._commits.put(None)
        for t in self._committers:
            t.join(timeout=60)
        self._token.undeclare()
        for sub in self._subs:
            sub.undeclare()
        self.peers.close()
        self._status.undeclare()
        self._nes_query.undeclare()
        self._query_workers.shutdown(wait=True, cancel_futures=True)
        self._nes_episode.undeclare()
        self._nes_record.undeclare()
        self.batches.close()
