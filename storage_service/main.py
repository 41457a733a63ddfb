"""`flywheel storage`: the NeverEnding Storage service."""

from __future__ import annotations

import argparse
import logging

from wire.cli import UserError, add_bus_arguments, bus_config, stop_event_on_signals
from storage_service.config import StorageConfig
from storage_service.metadata import StorageConflict
from storage_service.service import StorageService, open_store
from wire.bus import open_session

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("storage", help="run the storage service: every episode on the bus made durable")
    p.add_argument("--data-dir", default="data", help="episode files and the SQLite metadata (default ./data)")
    p.add_argument("--db", default=None, metavar="URL", help="metadata database URL (default SQLite in the data dir; "
                   "postgresql://user@host:port/db for PostgreSQL)")
    p.add_argument("--storage-id", default="storage-0",
                   help="this storage's name on the bus and on the episode rows it stores (default %(default)s)")
    p.add_argument("--actors", default="*", metavar="PATTERNS",
                   help="this storage's share of the episodes: comma-separated actor ids or patterns with $* "
                        "('robot1-$*': ids that begin robot1-); default every actor (*). Storages sharing one "
                        "database must have disjoint shares (docs/CLUSTER.md)")
    p.add_argument("--require-identity", action="store_true",
                   help="with certificates: take episode data only signed by a process certificate (flywheel certs "
                        "--ids actor:ID), and only under that actor id (docs/SECURITY.md)")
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
    bus = bus_config(args)
    try:
        config = StorageConfig(bus=bus, data_dir=args.data_dir, db_url=args.db, storage_id=args.storage_id,
                               actors=tuple(p.strip() for p in args.actors.split(",")),
                               require_identity=args.require_identity,
                               incomplete_after_s=args.incomplete_after_s, max_episode_bytes=args.max_episode_bytes,
                               max_partial_bytes=args.max_partial_bytes,
                               max_batches_per_episode=args.max_batches_per_episode, inbox_bytes=args.inbox_bytes,
                               query_threads=args.query_threads,
                               query_timeout_s=args.query_timeout_s, max_reply_bytes=args.max_reply_bytes)
    except ValueError as e:
        raise UserError(str(e)) from None
    stop = stop_event_on_signals()
    metadata = open_store(config)
    try:
        with open_session(config.bus) as session:
            try:
                service = StorageService(config, session, metadata)
            except StorageConflict as e:  # another storage owns some of these episodes, or has this id
                raise UserError(str(e)) from None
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
