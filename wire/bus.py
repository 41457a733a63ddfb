"""One typed bus configuration that becomes a `zenoh.Config`, and the publishing rules.

With certificates (docs/SECURITY.md) a session speaks mutual TLS, and what it puts on the signed key
families (acks, policy, episodes) or asks on a signed request key (nes/record) carries a signature by
its certificate in the Zenoh attachment (wire.signing); `sender_problem` and `sender_of` are the
receiver's checks.

Zenoh's default congestion control is DROP, which loses messages even on loopback; every data and
weights publisher here is reliable with `CongestionControl.BLOCK`. Under BLOCK a consumer stalled
longer than `block_timeout_ms` gets its link closed; delivery is made certain by acknowledgements above
the bus, so a closed link costs a reconnect and a resend, never an acknowledged episode. The timeout is
long (60 s) so that a storage service stalled for a while is waited for rather than cut off. Its price:
a put blocked on a full queue when a link dies holds the session on that link past its 10 s lease
until the timeout ends, so after a long network cut such a client reconnects up to 60 s late (measured
in Zenoh 1.10; docs/PROTOCOL.md, section 1, says why the timeout was not shortened).
"""

from __future__ import annotations

import hashlib
import ipaddress
import json
import logging
import os
import re
import socket
import threading
import time
from dataclasses import dataclass, field, replace

import zenoh

from wire.access import access_control_config
from wire.errors import WireError
from wire.signing import UNVERIFIED, Sender, SenderCheck, Signer, is_signed_key
from wire.keys import NAMESPACE_RE

MODES = ("peer", "client", "router")
ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/[^\s]+$")
SECURE_PROTOCOLS = ("tls", "quic")
SECURITY_HINT = ("use tls/ endpoints with --tls-ca, --tls-cert and --tls-key (`flywheel certs` makes them; "
                 "docs/SECURITY.md), or --insecure-plaintext on a network you trust")

log = logging.getLogger(__name__)


def check_endpoint(name: str, endpoint: object) -> str:
    if not isinstance(endpoint, str) or not ENDPOINT_RE.match(endpoint):
        raise WireError(name, f"{endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447")
    if endpoint.startswith(("tcp/", "udp/", "tls/", "quic/", "ws/")):
        host, _, port = endpoint.split("/", 1)[1].rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise WireError(name, f"{endpoint!r} needs host:port with a port in 0..65535")
    return endpoint


def endpoint_host(endpoint: str) -> str:
    return endpoint.split("/", 1)[1].split("#", 1)[0].rpartition(":")[0]


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether an endpoint stays on this machine (localhost, 127.0.0.0/8, ::1, or a Unix socket)."""
    if endpoint.startswith("unixsock-stream/"):
        return True
    host = endpoint_host(endpoint)
    try:
        return host == "localhost" or ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a DNS name: it may resolve anywhere
        return False


class BusUnreachableError(WireError):
    """A client's router (in a Flywheel cluster: storage, the hub) did not answer within the wait."""

    def __init__(self, endpoints: tuple[str, ...], waited_s: float) -> None:
        self.endpoints, self.waited_s = endpoints, waited_s
        super().__init__("bus.connect", f"no storage answered at {', '.join(endpoints)} within {waited_s:g} s; "
                                        f"{start_hint(endpoints)}")

    def __str__(self) -> str:  # the command line's one line: the problem, without the field's name
        return self.problem


def start_hint(endpoints: tuple[str, ...]) -> str:
    """How to start the hub a client waits for (storage is the cluster's router, docs/CLUSTER.md)."""
    return f"start it with `flywheel storage --listen {endpoints[0]}`, or point --connect at a running one"


NOTICE_AFTER_S = 2.0
"""A client still waiting for its router after this long says so, once (then keeps trying until its wait)."""


class BusSecurityError(WireError):
    """A bus config that would carry the cluster's traffic in the clear beyond this machine, or whose
    TLS, user/password or access control settings do not fit together."""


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
    """How long a BLOCK publisher waits on a stalled consumer before its link is closed (also how long a
    session whose link died under a blocked put waits before it reconnects: see the module's docstring)."""
    shared_memory: bool = True
    """Same-host shared memory for large payloads (Zenoh's default)."""
    max_message_bytes: int = 64 * 1024 * 1024
    """Largest message a receiver accepts (the codec's cap)."""
    tls_ca: str | None = None
    """PEM file of the CA every other process's certificate must be signed by (`flywheel certs`: ca.pem)."""
    tls_cert: str | None = None
    """PEM file of this process's certificate (its subject CN is its role), used to listen and to connect."""
    tls_key: str | None = None
    """PEM file of that certificate's private key."""
    tls_verify_name: bool = True
    """When connecting, check that the listener's certificate names the endpoint's host (its SAN)."""
    user: str | None = None
    """Zenoh usrpwd user name this process authenticates with (the role, when access control names users)."""
    password: str | None = field(default=None, repr=False)
    """That user's password."""
    users_file: str | None = None
    """A listener's usrpwd dictionary: one `user:password` per line; connecting processes must be in it."""
    access_control: bool = False
    """Enforce wire.access's role rules on what this process receives (the hub's job): needs TLS or users_file."""
    insecure_plaintext: bool = False
    """Allow plain tcp/udp/ws endpoints beyond loopback (off: such a config is refused when the session opens)."""
    connect_wait_s: float = 60.0
    """How long a client retries its first connection to a router that is not up yet before `open_session`
    gives up with BusUnreachableError (the command line's `--wait-for-storage-s`, default 10 there)."""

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
        if isinstance(self.connect_wait_s, bool) or not isinstance(self.connect_wait_s, (int, float)) \
                or not 0 <= self.connect_wait_s <= 86_400:
            raise WireError("bus.connect_wait_s", f"must be a number of seconds in [0, 86400], got {self.connect_wait_s!r}")
        for name in ("multicast_scouting", "shared_memory", "tls_verify_name", "access_control", "insecure_plaintext"):
            if not isinstance(getattr(self, name), bool):
                raise WireError(f"bus.{name}", "must be true or false")
        self._check_security_settings()

    def _check_security_settings(self) -> None:
        for name in ("tls_ca", "tls_cert", "tls_key", "user", "password", "users_file"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise BusSecurityError(f"bus.{name}", "must be a non-empty string")
        tls = (self.tls_ca, self.tls_cert, self.tls_key)
        if any(tls) and not all(tls):
            missing = [n for n, v in zip(("tls_ca", "tls_cert", "tls_key"), tls) if not v][0]
            raise BusSecurityError(f"bus.{missing}", "mutual TLS needs all three of tls_ca, tls_cert and tls_key")
        secure = [e for e in self.listen + self.connect if e.split("/", 1)[0] in SECURE_PROTOCOLS]
        if secure and not self.tls_cert:
            raise BusSecurityError("bus.tls_cert", f"{secure[0]} needs tls_ca, tls_cert and tls_key (--tls-ca, --tls-cert, --tls-key; "
                                                  "`flywheel certs` makes them, docs/SECURITY.md)")
        if (self.user is None) != (self.password is None):
            raise BusSecurityError("bus.password" if self.user else "bus.user", "user and password go together")
        if self.access_control and not (self.tls_cert or self.users_file):
            raise BusSecurityError("bus.access_control", "tells roles apart by certificate or user name: give TLS "
                                                  "settings or users_file")

    def transport_problem(self) -> str | None:
        """Why this config would send traffic in the clear beyond loopback, or None if it does not.

        Plain endpoints on loopback (or a Unix socket) are fine: development needs no certificates.
        Beyond it every endpoint must be tls/ or quic/ (mutual TLS), unless `insecure_plaintext`.
        Multicast scouting discovers peers beyond this machine, so it needs TLS on every endpoint.
        """
        if self.insecure_plaintext:
            return None
        for endpoint in self.listen + self.connect:
            if endpoint.split("/", 1)[0] not in SECURE_PROTOCOLS and not is_loopback_endpoint(endpoint):
                return f"{endpoint} would carry the bus in the clear beyond loopback; {SECURITY_HINT}"
        if self.multicast_scouting and not (self.listen and all(
                e.split("/", 1)[0] in SECURE_PROTOCOLS for e in self.listen + self.connect)):
            return f"multicast scouting finds peers beyond loopback, so every endpoint must be tls/ or quic/; {SECURITY_HINT}"
        return None

    def check_transport_security(self) -> None:
        """Raise BusSecurityError (one line, naming the endpoint and the fix) if `transport_problem`."""
        problem = self.transport_problem()
        if problem:
            raise BusSecurityError("bus", problem)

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
        return not self.multicast_scouting and all(is_loopback_endpoint(e) for e in self.listen + self.connect)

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
        if self.tls_cert:
            conf.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": self.tls_ca,
                "listen_certificate": self.tls_cert, "listen_private_key": self.tls_key,
                "connect_certificate": self.tls_cert, "connect_private_key": self.tls_key,
                "enable_mtls": True,  # a listener refuses a peer whose certificate the CA did not sign
                "verify_name_on_connect": self.tls_verify_name,
            }))
            if self.multicast_scouting and not self.insecure_plaintext:
                # scouted peers are reached at whatever locators they advertise: only encrypted ones
                conf.insert_json5("transport/link/protocols", json.dumps(list(SECURE_PROTOCOLS)))
        usrpwd = {}
        if self.user is not None:
            usrpwd.update(user=self.user, password=self.password)
        if self.users_file is not None:
            usrpwd["dictionary_file"] = self.users_file
        if usrpwd:
            conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if self.access_control:
            conf.insert_json5("access_control", json.dumps(access_control_config(
                self.namespace, by_certificate=self.tls_cert is not None, by_username=self.users_file is not None)))
        return conf


def open_session(config: BusConfig, *, wait_s: float | None = None, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a Zenoh session for `config` (use as a context manager: `with open_session(c) as s:`).

    A client needs its router to be up to open at all; this retries for up to `wait_s` seconds
    (default `config.connect_wait_s`; or until `stop` is set), so a client may start before the router,
    logs a warning naming the endpoint once it has waited `NOTICE_AFTER_S`, and then raises
    BusUnreachableError (one line: the endpoint and how to start storage there). Peers and routers open
    at once. A config that would carry the bus in the clear beyond loopback raises BusSecurityError first.
    """
    config.check_transport_security()
    for name in ("tls_ca", "tls_cert", "tls_key", "users_file"):
        path = getattr(config, name)
        if path is not None and not os.path.isfile(path):
            raise BusSecurityError(f"bus.{name}", f"{path} is not a file")
    try:
        senders = (Signer(config.tls_cert, config.tls_key), SenderCheck(config.tls_ca)) if config.tls_cert else None
    except (ValueError, TypeError, OSError) as e:  # not PEM, a key that is not the certificate's kind, unreadable
        raise BusSecurityError("bus.tls_cert", f"cannot use {config.tls_cert} / {config.tls_key} / {config.tls_ca}: "
                               f"{' '.join(str(e).split())}") from None
    wait_s = config.connect_wait_s if wait_s is None else wait_s
    began = time.monotonic()
    noticed = False
    while True:
        try:
            session = zenoh.open(config.to_zenoh())
            if senders is not None:
                _SENDERS[str(session.info.zid())] = senders
            return session
        except zenoh.ZError as e:
            if config.mode != "client":
                raise
            waited_s = time.monotonic() - began
            if waited_s >= wait_s or (stop is not None and stop.is_set()):
                raise BusUnreachableError(config.connect, wait_s) from None
            if not noticed and waited_s >= min(NOTICE_AFTER_S, wait_s / 2):
                log.warning("waiting up to %g s for storage at %s (%s)", wait_s, ", ".join(config.connect),
                            start_hint(config.connect))
                noticed = True
            log.info("bus: %s; retrying", e)
            (stop or threading.Event()).wait(min(0.5, max(0.0, wait_s - waited_s)))


# --- acks and weights bound to their sender (wire.signing) ----------------------------------------

_SENDERS: dict[str, tuple[Signer, SenderCheck]] = {}
"""Session id -> its certificate's signer and its CA's check, for sessions opened with certificates."""
_SIGNED_LATEST: dict[bytes, tuple[str, bytes]] = {}
"""Signed publications of this process by SHA-256 of the payload -> (key, attachment), so `reply_latest`
can answer a late joiner with the broadcast's own signature (a Query does not know its session)."""


def _senders(session: zenoh.Session) -> tuple[Signer, SenderCheck] | None:
    """The session's signer and its CA's check; None for a session opened without certificates."""
    return _SENDERS.get(str(session.info.zid())) if _SENDERS else None


def _signer(session: zenoh.Session, key: str) -> Signer | None:
    senders = _senders(session) if is_signed_key(key) else None
    return senders[0] if senders else None


def _attachment(session: zenoh.Session, key: str, payload: bytes) -> bytes | None:
    signer = _signer(session, key)
    return None if signer is None else signer.attachment(key, payload)


def sender_problem(session: zenoh.Session, sample: zenoh.Sample, role: str, payload: bytes | None = None) -> str | None:
    """Why `sample` (a subscriber's sample or a reply's) was not signed by `role`, or None if it was.

    A session opened without certificates has no CA to check against (loopback development): it
    accepts every sample. Give `payload` when already read, so a large one is not copied twice.
    """
    senders = _senders(session)
    if senders is None:
        return None
    attachment = attachment_bytes(sample)
    data = sample.payload.to_bytes() if payload is None else payload
    return senders[1].problem(str(sample.key_expr), data, attachment, role)


def sender_of(session: zenoh.Session, key: str, payload: bytes, attachment: bytes | None) -> Sender | str:
    """Who signed a message received on `key` (a sample's or a query's), or why no one of the cluster did.

    A session opened without certificates checks nothing: every message is `UNVERIFIED`'s.
    """
    senders = _senders(session)
    if senders is None:
        return UNVERIFIED
    return senders[1].sender(key, payload, attachment)


def attachment_bytes(entity: zenoh.Sample | zenoh.Query) -> bytes | None:
    return entity.attachment.to_bytes() if entity.attachment is not None else None


def get_signed(session: zenoh.Session, key: str, payload: bytes, timeout_s: float):
    """`session.get` with `payload`, signed (wire.signing) when `key` is a signed request of a session with
    certificates; returns the replies, as `session.get` does."""
    return session.get(key, payload=payload, attachment=_attachment(session, key, payload), timeout=timeout_s)


class SignedPublisher:
    """A publisher whose every put carries its session's signature (wire.signing); otherwise the publisher."""

    def __init__(self, publisher: zenoh.Publisher, signer: Signer) -> None:
        self._publisher, self._signer = publisher, signer
        self._key = str(publisher.key_expr)

    def put(self, payload: bytes, **options) -> None:
        payload = bytes(payload)
        attachment = self._signer.attachment(self._key, payload)
        self._publisher.put(payload, attachment=attachment, **options)
        if len(_SIGNED_LATEST) >= 16:
            _SIGNED_LATEST.clear()
        _SIGNED_LATEST[hashlib.sha256(payload).digest()] = (self._key, attachment)

    def __getattr__(self, name: str):
        return getattr(self._publisher, name)


def declare_data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher | SignedPublisher:
    """A publisher for data that must not be lost: reliable, BLOCK congestion control.

    On a signed key family (policy) of a session with certificates, its puts are signed.
    """
    publisher = session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
    signer = _signer(session, key)
    return publisher if signer is None else SignedPublisher(publisher, signer)


def put_data(session: zenoh.Session, key: str, payload: bytes) -> None:
    """One reliable, blocking put, for keys that change every message (episode steps, acks).

    On a signed key family (acks, episodes) of a session with certificates, the put is signed.
    """
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                attachment=_attachment(session, key, payload))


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
    """Answer a late joiner's query with the newest payload a service published, or an error if none yet.

    With certificates, the reply carries the signature its broadcast was published with (SignedPublisher)."""
    if latest is None:
        query.reply_err(missing)
        return
    key, attachment = _SIGNED_LATEST.get(hashlib.sha256(latest).digest(), (None, None)) if _SIGNED_LATEST else (None, None)
    # the broadcast's own signature, when it was signed for the key this reply goes out on
    query.reply(query.key_expr, latest, attachment=attachment if key == str(query.key_expr) else None)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for benchmarks and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
