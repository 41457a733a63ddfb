"""The command line every Flywheel service shares: the bus flags and how a service is stopped.

Every service's `main` (storage, actors, reward, learners, the sketch UI, eval, teleop) takes the same
bus flags, `--namespace --listen --connect --mode --multicast-scouting --max-message-bytes`, the
security flags `--tls-ca --tls-cert --tls-key --no-tls-verify-name --user --password-file --users-file
--access-control --insecure-plaintext` (docs/SECURITY.md), and turns them into a `wire.bus.BusConfig`
the same way; and every one of them stops cleanly on SIGINT or
SIGTERM (finish the step, seal what is open, exit), which is what `flywheel up` and any other
supervisor rely on. Both are part of what a process must do to take part in a cluster, so they live
with the protocol, below every service.

    add_bus_arguments(parser, listen_by_default=False)   # a client of the hub
    session = open_session(bus_config(args))
    stop = stop_event_on_signals()

A user's mistake (a bad value, a missing directory, a service that is not running) is raised as
`UserError` (or, from the wire, `BusSecurityError` / `BusUnreachableError`); `flywheel`'s `main` prints
it as one line on stderr and exits with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from wire.bus import BusConfig
from wire.errors import WireError

DEFAULT_WAIT_FOR_STORAGE_S = 5.0
"""How long a client command waits for storage (the hub) to answer before it gives up, by default: short,
so that a command run without storage says so within seconds (`flywheel up` starts storage and waits
for it to answer before it starts anything else)."""

DEFAULT_PORT = 7447
"""The hub's (storage's) loopback port when no endpoint is given."""


class UserError(Exception):
    """A mistake the user can fix (a bad value, a missing file or service): `flywheel` prints it as one
    line on stderr, `flywheel <command>: <message>`, and exits with code 2."""


USER_ERRORS = (UserError, WireError)
"""What `flywheel`'s main reports as a user error (WireError: a bad config value, an unreachable hub,
an insecure bus)."""


def count_or_forever(text: str) -> int | None:
    """An argparse type for `--episodes N|forever` style flags: a count >= 0, or None for 'forever'."""
    if text == "forever":
        return None
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a whole number >= 0 or 'forever'")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give a whole number >= 1")
    return value


class _DeprecatedSpelling(argparse.Action):
    """An old flag name that still works: stores its (already converted and checked) value like the new
    one, after a one-line note to use the new name."""

    def __init__(self, option_strings, dest, new_name: str, **kwargs):
        super().__init__(option_strings, dest, **kwargs)
        self.new_name = new_name

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: {option_string} is deprecated, use {self.new_name}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_deprecated_spelling(p: argparse.ArgumentParser, old: str, new: str, **kwargs) -> None:
    """Keep `old` working as another spelling of the flag `new` (same dest, type, choices, passed in
    `kwargs`), hidden from --help, with a one-line deprecation note on stderr when it is used."""
    p.add_argument(old, action=_DeprecatedSpelling, new_name=new, help=argparse.SUPPRESS, default=argparse.SUPPRESS,
                   **kwargs)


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
    g.add_argument("--no-shared-memory", dest="shared_memory", action="store_false",
                   help="no Zenoh shared memory for large payloads between processes of this host (each peer's "
                        "16 MB segment is otherwise mapped for the process's life; docs/BENCHMARKS.md, soak)")
    g.add_argument("--block-timeout-ms", type=int, default=BusConfig.block_timeout_ms, metavar="MS",
                   help="how long a reliable put waits on a stalled consumer before the link is closed and "
                        f"re-made (default {BusConfig.block_timeout_ms}; docs/PROTOCOL.md)")
    if not listen_by_default:
        g.add_argument("--wait-for-storage-s", type=float, default=DEFAULT_WAIT_FOR_STORAGE_S, metavar="S",
                       help=f"how long to wait for storage (the hub) to answer at start before exiting with "
                            f"code 2 (default {DEFAULT_WAIT_FOR_STORAGE_S:g}; a deploy that starts it later "
                            "may wait longer)")
    s = p.add_argument_group("bus security (docs/SECURITY.md; `flywheel certs` makes the files)")
    s.add_argument("--tls-ca", metavar="PEM", help="CA certificate every peer's certificate must be signed by")
    s.add_argument("--tls-cert", metavar="PEM", help="this process's certificate (CN = its role); with --tls-key and "
                   "--tls-ca, tls/ endpoints use mutual TLS")
    s.add_argument("--tls-key", metavar="PEM", help="the private key of --tls-cert")
    s.add_argument("--no-tls-verify-name", dest="tls_verify_name", action="store_false",
                   help="do not check that a listener's certificate names the host connected to")
    s.add_argument("--user", help="Zenoh user/password authentication: this process's user name (its role)")
    s.add_argument("--password-file", metavar="FILE", help="file holding --user's password (one line)")
    s.add_argument("--users-file", metavar="FILE", help="listener: the user:password lines of who may connect")
    s.add_argument("--access-control", action="store_true",
                   help="enforce the role rules (who may put policies, episodes, acks, answer NES) on what this "
                        "process receives; the hub's job")
    s.add_argument("--insecure-plaintext", action="store_true",
                   help="allow plain tcp/udp/ws endpoints beyond loopback (refused otherwise)")
    p.set_defaults(listen_by_default=listen_by_default)


def read_password(path: str | None) -> str | None:
    """The first line of a password file, or None without one."""
    if path is None:
        return None
    with open(path, encoding="utf-8") as f:
        return f.readline().rstrip("\r\n")


def bus_config(args: argparse.Namespace) -> BusConfig:
    listen, connect = args.listen or [], args.connect or []
    if not listen and not connect and not args.multicast_scouting:
        endpoint = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
        listen, connect = (endpoint, []) if args.listen_by_default else ([], endpoint)
    mode = "peer" if args.mode == "client" and not connect else args.mode  # a client needs somewhere to connect
    config = BusConfig(namespace=args.namespace, mode=mode, listen=tuple(listen), connect=tuple(connect),
                       multicast_scouting=args.multicast_scouting, max_message_bytes=args.max_message_bytes,
                       block_timeout_ms=getattr(args, "block_timeout_ms", BusConfig.block_timeout_ms),
                       shared_memory=getattr(args, "shared_memory", BusConfig.shared_memory),
                       tls_ca=args.tls_ca, tls_cert=args.tls_cert, tls_key=args.tls_key,
                       tls_verify_name=args.tls_verify_name, user=args.user, password=read_password(args.password_file),
                       users_file=args.users_file, access_control=args.access_control,
                       insecure_plaintext=args.insecure_plaintext,
                       connect_wait_s=getattr(args, "wait_for_storage_s", BusConfig.connect_wait_s))
    config.check_transport_security()  # refused at start, in one line, before anything else is opened
    return config


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service loop can finish its step and exit cleanly."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop
