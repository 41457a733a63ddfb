"""`flywheel storage`: the NeverEnding Storage service."""

from __future__ import annotations

import argparse
import logging

from wire.cli import add_bus_arguments, bus_config, stop_event_on_signals
from storage_service.config import StorageConfig
from storage_service.service import StorageService, open_store
from wire.bus import open_session

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("storage", help="run the storage service: every episode on the bus made durable")
    p.add_argument("--data-dir", default="data", help="episode files and the SQLite metadata (default ./data)")
    p.add_argument("--db", default=None, metavar="URL", help="metadata database URL (default SQLite in the data dir; "
                   "postgresql://user@host:port/db for PostgreSQL)")
    p.add_argument("--storage-id", default="storage-0")
    p.add_argument("--incomplete-after-s", type=float, default=120.0,
                   help="record an episode whose actor went quiet this long as incomplete")
    limits = p.add_argument_group("limits on what hostile or broken senders can hold (docs/STORAGE.md)")
    limits.add_argument("--max-episode-bytes", type=int, default=StorageConfig.max_episode_bytes,
                        help="encoded bytes one episode may hold before its end (default %(default)s)")
    limits.add_argument("--max-partial-bytes", type=int, default=StorageConfig.max_partial_bytes,
                        help="encoded bytes all partial episodes may hold together (default %(default)s)")
    limits.add_argument("--inbox-bytes", type=int, default=StorageConfig.inbox_bytes,
                        help="bytes buffered between Zenoh and the ingest loop before publishers block (default %(default)s)")
    limits.add_argument("--max-batches-per-episode", type=int, default=StorageConfig.max_batches_per_episode,
                        help="batches one episode may have (default %(default)s)")
    queries = p.add_argument_group("NES queries over the bus")
    queries.add_argument("--query-threads", type=int, default=StorageConfig.query_threads,
                         help="queries answered at once, each on its own read-only connection (default %(default)s)")
    queries.add_argument("--query-timeout-s", type=float, default=StorageConfig.query_timeout_s,
                         help="cancel a query running longer (default %(default)s)")
    queries.add_argument("--max-reply-bytes", type=int, default=StorageConfig.max_reply_bytes,
                         help="most bytes of one query reply; rows beyond are cut, `truncated` set (default %(default)s)")
    add_bus_arguments(p, listen_by_default=True)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    config = StorageConfig(bus=bus_config(args), data_dir=args.data_dir, db_url=args.db, storage_id=args.storage_id,
                           incomplete_after_s=args.incomplete_after_s, max_episode_bytes=args.max_episode_bytes,
                           max_partial_bytes=args.max_partial_bytes,
                           max_batches_per_episode=args.max_batches_per_episode, inbox_bytes=args.inbox_bytes,
                           query_threads=args.query_threads,
                           query_timeout_s=args.query_timeout_s, max_reply_bytes=args.max_reply_bytes)
    stop = stop_event_on_signals()
    metadata = open_store(config)
    try:
        with open_session(config.bus) as session:
            service = StorageService(config, session, metadata)
            print(f"storage {config.storage_id}: ready on {', '.join(config.bus.listen or config.bus.connect)}; "
                  f"data in {config.data_dir}", flush=True)
            try:
                service.run(stop)
            finally:
                service.close()
    finally:
        metadata.close()
    print(f"storage {config.storage_id}: stopped; {dict(service.stats)}", flush=True)
    return 0
