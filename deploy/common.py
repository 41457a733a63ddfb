"""Pieces every service's `main()` shares: bus flags, signal handling."""

from __future__ import annotations

import argparse
import ctypes
import json
import signal
import socket
import threading

from wire.bus import BusConfig, open_session
from wire.keys import Keys

DEFAULT_PORT = 7447


def add_bus_arguments(p: argparse.ArgumentParser, *, listen_by_default: bool) -> None:
    g = p.add_argument_group("bus")
    g.add_argument("--namespace", default="default", help="cluster namespace (keys flywheel/<ns>/...)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on (default: tcp/127.0.0.1:{DEFAULT_PORT} for this service)"
                   if listen_by_default else "Zenoh endpoint to listen on")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to" + ("" if listen_by_default else f" (default tcp/127.0.0.1:{DEFAULT_PORT})"))
    # The hub (storage) is a router; the others are its clients. A peer that only connects to a router
    # is not routed to other peers (measured: a learner's weights never reached peer actors).
    g.add_argument("--mode", default="router" if listen_by_default else "client", choices=("peer", "client", "router"),
                   help="Zenoh mode (default: router, the hub the others connect to)" if listen_by_default
                   else "Zenoh mode (default client of the hub)")
    g.add_argument("--multicast-scouting", action="store_true", help="find peers by multicast (off by default)")
    g.add_argument("--max-message-bytes", type=int, default=64 * 1024 * 1024,
                   help="largest message accepted (default 64 MiB)")
    p.set_defaults(listen_by_default=listen_by_default)


def bus_config(args: argparse.Namespace) -> BusConfig:
    listen, connect = args.listen or [], args.connect or []
    if not listen and not connect and not args.multicast_scouting:
        endpoint = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
        listen, connect = (endpoint, []) if args.listen_by_default else ([], endpoint)
    mode = "peer" if args.mode == "client" and not connect else args.mode  # a client needs somewhere to connect
    return BusConfig(namespace=args.namespace, mode=mode, listen=tuple(listen), connect=tuple(connect),
                     multicast_scouting=args.multicast_scouting, max_message_bytes=args.max_message_bytes)


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service loop can finish its step and exit cleanly."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for benchmarks and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def storage_status(endpoint: str, namespace: str, *, storage_id: str = "storage-0", timeout_s: float = 1.0) -> dict | None:
    """The storage service's counters from its status queryable, or None if it does not answer (yet)."""
    with open_session(BusConfig(namespace=namespace, connect=(endpoint,))) as session:
        for reply in session.get(Keys(namespace).status("storage", storage_id), timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    return None


def die_with_parent() -> None:
    """Run in a child between fork and exec (`preexec_fn`): it gets SIGTERM when its parent dies (Linux
    PR_SET_PDEATHSIG), so a SIGKILLed `flywheel up` leaves no orphans holding ports; and SIGINT/SIGTERM
    act by default again (a shell's background job inherits SIGINT ignored, and the `rerun` hub is
    stopped with SIGINT)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
        for signum in (signal.SIGINT, signal.SIGTERM):
            libc.signal(signum, 0)  # SIG_DFL; libc, not signal.signal: no Python-level handler state here
    except (OSError, AttributeError):
        pass
