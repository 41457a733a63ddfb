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
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zenoh

from storage_service.assembler import EpisodeAssembler, EpisodeRejected, Partial, ReadyEpisode
from storage_service.batch_server import BatchServer
from storage_service.config import StorageConfig
from storage_service.metadata import EpisodeRow, MetadataStore, open_metadata
from wire import codec
from wire.access import roles_allowed
from wire.bus import attachment_bytes, put_data, sender_of
from wire.episode_file import EpisodeFileWriter
from wire.errors import WireError
from wire.keys import Keys
from wire.nes import encode_query_reply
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
        self._sub = session.declare_subscriber(self.keys.all_episodes(), self._on_sample)
        self._status = session.declare_queryable(self.keys.status("storage", config.storage_id), self._on_status)
        self._nes_query = session.declare_queryable(self.keys.nes_query(), self._on_nes_query)
        self._nes_episode = session.declare_queryable(self.keys.nes_episode(), self._on_nes_episode)
        self._nes_record = session.declare_queryable(self.keys.nes_record(), self._on_nes_record)
        self.batches = BatchServer(session, self.keys, metadata, config.data_dir)  # fixed-ratio training batches
        # Declared last: actors resend unacknowledged episodes when they see this token.
        self._token = session.liveliness().declare_token(self.keys.alive("storage", config.storage_id))

    # --- Zenoh threads -------------------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Blocks when the inbox is full: back-pressure reaches the publishers through BLOCK.
        self._inbox.put(str(sample.key_expr), sample.payload.to_bytes(), attachment_bytes(sample))

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status("storage", self.config.storage_id), json.dumps(self.status()).encode())  # its own key: who answers a wildcard

    def _on_nes_query(self, query: zenoh.Query) -> None:
        # Zenoh runs a link's callbacks one at a time: answering here would make every query (and the
        # rest of that link's traffic) wait behind a slow one. A worker answers; the query stays open.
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
            query.reply(query.key_expr, (self.config.data_dir / row.file_path).read_bytes())
        except Exception as e:
            self._count("queries_refused")
            query.reply_err(f"{type(e).__name__}: {e}".encode())

    def _on_nes_record(self, query: zenoh.Query) -> None:
        """Store a RewardSketch, RewardModelRecord, RewardAnnotation or PolicyWeights; reply {"status": ...}."""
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
            earlier = self.metadata.sketches(sketch.episode_id)
            if any(s.annotator == sketch.annotator and np.array_equal(s.values, sketch.values) for s in earlier):
                self._sketch_ids.add(sketch.sketch_id)
                return False  # a resubmission after a lost reply (ids are not stored; the values are)
            self.metadata.add_sketch(sketch.episode_id, sketch.annotator, sketch.task, sketch.values, writer_role)
            self._sketch_ids.add(sketch.sketch_id)
            return True

    def status(self) -> dict:
        with self._stats_lock:
            stats = dict(self.stats)
            rejections = dict(self.rejections)
        return {**stats, "rejected_by_reason": rejections, "partial_episodes": len(self.assembler),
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

    def handle(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """One episode message, with its Zenoh attachment (the sender's signature, wire.signing)."""
        self._count("received", 1)
        try:
            where = self.keys.parse_episode_key(key)
            sender = self._writer(key, payload, attachment, EPISODE_WRITERS, "episode messages")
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
            content_sha256=ready.content_sha256, writer_role=ready.writer_role,
        )
        inserted = self.metadata.record_episode(row)
        self._fault("after_row")
        if not inserted:  # another writer of this database stored the id first (checked before, in ingest)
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
                                       stored_time_ns=time.time_ns(),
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
        self._sub.undeclare()
        self._status.undeclare()
        self._nes_query.undeclare()
        self._query_workers.shutdown(wait=True, cancel_futures=True)
        self._nes_episode.undeclare()
        self._nes_record.undeclare()
        self.batches.close()
