"""One typed bus configuration that becomes a `zenoh.Config`, and the publishing rules.

Zenoh's default congestion control is DROP, which loses messages even on loopback; every data and
weights publisher here is reliable with `CongestionControl.BLOCK`. Under BLOCK a consumer stalled
longer than `block_timeout_ms` gets its link closed, so that timeout is long (a storage service busy
fsyncing must not be cut off), and delivery is still made certain by acknowledgements above the bus.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from dataclasses import dataclass, replace

import zenoh

from wire.errors import WireError
from wire.keys import NAMESPACE_RE

MODES = ("peer", "client", "router")
ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/[^\s]+$")
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")

log = logging.getLogger(__name__)


def check_endpoint(name: str, endpoint: object) -> str:
    if not isinstance(endpoint, str) or not ENDPOINT_RE.match(endpoint):
        raise WireError(name, f"{endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447")
    if endpoint.startswith(("tcp/", "udp/", "tls/", "quic/", "ws/")):
        host, _, port = endpoint.split("/", 1)[1].rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise WireError(name, f"{endpoint!r} needs host:port with a port in 0..65535")
    return endpoint


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus."""

    namespace: str = "default"
    """Cluster namespace: the second segment of every key (see wire.keys)."""
    mode: str = "peer"
    """Zenoh mode: "peer" (mesh), "client" (through a router), or "router"."""
    listen: tuple[str, ...] = ()
    """Endpoints this process listens on, e.g. ("tcp/127.0.0.1:7447",)."""
    connect: tuple[str, ...] = ()
    """Endpoints this process connects to."""
    multicast_scouting: bool = False
    """Find peers by UDP multicast. Off by default: explicit endpoints keep clusters (and tests) apart."""
    block_timeout_ms: int = 60_000
    """How long a BLOCK publisher waits on a stalled consumer before its link is closed."""
    shared_memory: bool = True
    """Same-host shared memory for large payloads (Zenoh's default)."""
    max_message_bytes: int = 64 * 1024 * 1024
    """Largest message a receiver accepts (the codec's cap)."""

    def __post_init__(self) -> None:
        if not isinstance(self.namespace, str) or not NAMESPACE_RE.match(self.namespace):
            raise WireError("bus.namespace", f"{self.namespace!r} must match {NAMESPACE_RE.pattern}")
        if self.mode not in MODES:
            raise WireError("bus.mode", f"must be one of {MODES}, got {self.mode!r}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (tuple, list)):
                raise WireError(f"bus.{name}", "must be a list of endpoints")
            object.__setattr__(self, name, tuple(check_endpoint(f"bus.{name}", e) for e in value))
        if self.mode == "client" and not self.connect:
            raise WireError("bus.connect", "client mode needs at least one endpoint to connect to")
        if not self.multicast_scouting and not (self.listen or self.connect):
            raise WireError("bus", "with multicast scouting off, give listen or connect endpoints, or nothing can meet")
        for name, lo, hi in (("block_timeout_ms", 100, 3_600_000), ("max_message_bytes", 1024, 2**31)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise WireError(f"bus.{name}", f"must be an integer in [{lo}, {hi}], got {value!r}")
        for name in ("multicast_scouting", "shared_memory"):
            if not isinstance(getattr(self, name), bool):
                raise WireError(f"bus.{name}", "must be true or false")

    @classmethod
    def loopback(cls, port: int, *, listen: bool = True, **overrides) -> BusConfig:
        """A hermetic config: listen on (or connect to) tcp/127.0.0.1:<port>, scouting off."""
        endpoint = (f"tcp/127.0.0.1:{port}",)
        return cls(listen=endpoint if listen else (), connect=() if listen else endpoint, **overrides)

    @classmethod
    def from_dict(cls, values: dict) -> BusConfig:
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise WireError(f"bus.{sorted(unknown)[0]}", "unknown bus setting")
        return cls(**values)

    def with_(self, **changes) -> BusConfig:
        return replace(self, **changes)

    def is_loopback_only(self) -> bool:
        return not self.multicast_scouting and all(
            e.split("/", 1)[1].rpartition(":")[0] in LOOPBACK_HOSTS for e in self.listen + self.connect
        )

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        # Once connected, keep re-connecting when the other side restarts (a client otherwise waits
        # for the default retry period); `open_session` retries the first connection itself.
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2}))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5(
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            json.dumps(self.block_timeout_ms * 1000),  # Zenoh takes microseconds
        )
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        return conf


def open_session(config: BusConfig, *, wait_s: float = 60.0, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a Zenoh session for `config` (use as a context manager: `with open_session(c) as s:`).

    A client needs its router to be up to open at all; this retries for up to `wait_s` seconds
    (or until `stop` is set), so a client may start before the router. Peers and routers open at once.
    """
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(config.to_zenoh())
        except zenoh.ZError as e:
            if config.mode != "client" or time.monotonic() > deadline or (stop is not None and stop.is_set()):
                raise
            log.info("bus: %s; retrying", e)
            (stop or threading.Event()).wait(0.5)


def declare_data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for data that must not be lost: reliable, BLOCK congestion control."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )


def put_data(session: zenoh.Session, key: str, payload: bytes) -> None:
    """One reliable, blocking put, for keys that change every message (episode steps, acks)."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def wait_until_matched(entity: zenoh.Publisher | zenoh.Querier, timeout_s: float) -> bool:
    """Block until a subscriber (publisher) or queryable (querier) on the other side matches.

    Returns False on timeout. Uses Zenoh's matching listener, so no polling interval is guessed.
    """
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        if entity.matching_status.matching:
            return True
        return matched.wait(timeout_s)
    finally:
        listener.undeclare()


def reply_latest(query: zenoh.Query, latest: bytes | None, missing: bytes = b"no policy published yet") -> None:
    """Answer a late joiner's query with the newest payload a service published, or an error if none yet."""
    if latest is None:
        query.reply_err(missing)
    else:
        query.reply(query.key_expr, latest)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for benchmarks and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
