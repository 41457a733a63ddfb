"""Serves fixed-ratio training batches on `flywheel/<ns>/nes/batches` (docs/BATCHES.md).

    server = BatchServer(session, keys, metadata, data_dir)   # owned by the storage service
    ...
    server.close()

A query's payload is UTF-8 JSON {"sampler": {SamplerConfig fields}, "count": n}; the answer is n
replies, each one encoded TrainingBatch, or one reply error with the reason (a bad filter, an empty
subset, a malformed request). Samplers are cached per config (canonical JSON), so a learner's
successive requests continue one random stream and reuse its episode cache. Queries are answered
on one worker thread, never on Zenoh's, so sampling and file reads never stall the session.

With several storages on one database (docs/CLUSTER.md), one of them answers (`answers`), drawing from
every storage's episodes: those whose files another storage holds are fetched from it (`fetch`).
"""

from __future__ import annotations

import collections
import json
import logging
import queue
import threading
from dataclasses import asdict
from collections.abc import Callable
from pathlib import Path

import zenoh

from storage_service.metadata import EpisodeRow, MetadataStore
from storage_service.sampler import FixedRatioSampler, SamplerConfig, SamplerError
from wire import codec
from wire.episode_file import EpisodeData
from wire.keys import Keys

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 64 * 1024


class BatchServer:
    def __init__(self, session: zenoh.Session, keys: Keys, metadata: MetadataStore, data_dir: str | Path, *,
                 max_batches_per_query: int = 64, max_samplers: int = 8, queue_size: int = 64,
                 storage_id: str = "", answers: Callable[[], bool] = lambda: True,
                 fetch: Callable[[EpisodeRow], EpisodeData] | None = None) -> None:
        """storage_id: this storage's (rows of others are read through `fetch`); answers: whether this
        storage answers batch requests now (with several storages sharing the rows, one does)."""
        self.session = session
        self.storage_id = storage_id
        self.answers = answers
        self.fetch = fetch
        self.keys = keys
        self.metadata = metadata
        self.data_dir = Path(data_dir)
        self.max_batches_per_query = max_batches_per_query
        self.max_samplers = max_samplers
        self.stats: collections.Counter[str] = collections.Counter()
        self._samplers: collections.OrderedDict[str, FixedRatioSampler] = collections.OrderedDict()
        self._queries: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=queue_size)
        self._worker = threading.Thread(target=self._serve, name="storage-batches", daemon=True)
        self._worker.start()
        self._queryable = session.declare_queryable(keys.nes_batches(), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        # Zenoh's thread: hand over and return at once.
        if not self.answers():
            return  # another storage sharing these rows answers
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self.stats["queries_busy"] += 1
            query.reply_err(b"BatchServerBusy: too many batch requests waiting; retry")

    def _serve(self) -> None:
        while True:
            query = self._queries.get()
            if query is None:
                return
            try:
                self.answer(query)
            finally:
                query.drop()  # finalise now: the getter learns that no more replies come

    def answer(self, query: zenoh.Query) -> None:
        """Reply to one request with its batches, or with one error reply."""
        sent = 0
        try:
            sampler, count = self._parse(query.payload.to_bytes() if query.payload is not None else b"")
            for _ in range(count):
                query.reply(query.key_expr, codec.encode(sampler.sample()))
                sent += 1
            self.stats["batches_sent"] += sent
        except Exception as e:  # every failure becomes the reply, never a dead queryable
            if not isinstance(e, (SamplerError, ValueError)):
                log.exception("batches: request failed after %d batches", sent)
            self.stats["queries_refused"] += 1
            query.reply_err(f"{type(e).__name__}: {e}".encode())

    def _parse(self, payload: bytes) -> tuple[FixedRatioSampler, int]:
        if len(payload) > MAX_REQUEST_BYTES:
            raise ValueError(f"a batch request is at most {MAX_REQUEST_BYTES} bytes")
        try:
            request = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise ValueError('the payload must be JSON {"sampler": {...}, "count": n}') from None
        if not isinstance(request, dict) or set(request) != {"sampler", "count"}:
            raise ValueError('the payload must be JSON with exactly "sampler" and "count"')
        count = request["count"]
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= self.max_batches_per_query:
            raise ValueError(f"count must be an integer in [1, {self.max_batches_per_query}], got {count!r}")
        config = SamplerConfig.from_dict(request["sampler"])
        return self._sampler(config), count

    def _sampler(self, config: SamplerConfig) -> FixedRatioSampler:
        key = json.dumps(asdict(config), sort_keys=True)
        sampler = self._samplers.get(key)
        if sampler is None:
            sampler = FixedRatioSampler(self.metadata, self.data_dir, config,  # raises for a bad filter
                                        storage_id=self.storage_id, fetch=self.fetch)
            self._samplers[key] = sampler
            while len(self._samplers) > self.max_samplers:
                self._samplers.popitem(last=False)
        self._samplers.move_to_end(key)
        return sampler

    def close(self) -> None:
        self._queryable.undeclare()
        self._queries.put(None)
        self._worker.join(timeout=30)
