"""`flywheel sketch`: serve the reward-sketch UI on 127.0.0.1 for a running NES (docs/SKETCHING.md)."""

from __future__ import annotations

import argparse
import logging

from wire.cli import add_bus_arguments, bus_config, stop_event_on_signals
from reward_service.sketch_ui.server import SketchApi, SketchServer, SketchUiConfig
from wire.bus import open_session
from wire.keys import Keys
from wire.nes import NesClient

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("sketch", help="serve the reward-sketch web UI (127.0.0.1 only) for a running NES")
    p.add_argument("--port", type=int, default=8765, help="HTTP port on 127.0.0.1 (default 8765; 0 = any free)")
    p.add_argument("--task", default=None, help="task preselected on the page")
    p.add_argument("--annotator", default=None, metavar="NAME", help="annotator name preselected on the page")
    p.add_argument("--filter", default=None, metavar="SQL",
                   help="default work queue: a WHERE clause over episodes, or a SELECT returning episode_id "
                        "(default: complete episodes not yet sketched for the task, demonstrations first)")
    p.add_argument("--nes-timeout-s", type=float, default=10.0, help="timeout of each NES request (default 10)")
    add_bus_arguments(p, listen_by_default=False)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    config = SketchUiConfig(port=args.port, task=args.task, annotator=args.annotator, filter=args.filter)
    bus = bus_config(args)
    stop = stop_event_on_signals()
    with open_session(bus) as session:
        api = SketchApi(NesClient(session, Keys(bus.namespace), timeout_s=args.nes_timeout_s), config)
        with SketchServer(api) as server:
            print(f"sketch: open {server.url} (NES via {', '.join(bus.connect or bus.listen) or 'scouting'}, "
                  f"namespace {bus.namespace}); Ctrl-C stops", flush=True)
            stop.wait()
    print("sketch: stopped", flush=True)
    return 0
