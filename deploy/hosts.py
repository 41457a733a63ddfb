"""A cluster on several hosts, described in one TOML file: which host runs which process.

    [[hosts]]
    name = "nes1"                 # what `flywheel up --host nes1` runs
    address = "10.0.0.1"          # how the other hosts reach it (its certificates' SAN)
    services = ["storage"]        # among storage, sketcher, reward, learner
    [[hosts]]
    name = "gpu1"
    address = "10.0.0.2"
    services = ["learner", "reward", "sketcher"]
    [[actors]]
    policy = "agent"
    host = "robot1"               # every actor group names its host

`flywheel up --config cluster.toml --host NAME` plans the whole cluster as on one machine (actor ids
and seeds numbered over every host, so they are the same on each) and starts only the processes
placed on NAME. The storage host is the hub: storage listens on `tls/<its address>:<port>` as the
Zenoh router, and every other process, on every host, connects to that endpoint as its client. Each
host's processes hold that host's certificates, `<[security] certs>/<address>/` (what `flywheel certs
--hosts <addresses>` makes) unless the host names its own `certs` folder. docs/CLUSTER.md, "Several
hosts".
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, fields

SERVICES = ("storage", "sketcher", "reward", "learner")
"""The processes a host can hold besides actors (which are placed per `[[actors]]` group)."""


@dataclass(frozen=True)
class Host:
    name: str
    """What `flywheel up --host` names; also a label in logs."""
    address: str
    """The address (or DNS name) the other hosts reach this one at: the storage host's is the bus endpoint."""
    services: tuple[str, ...] = ()
    """The non-actor processes placed here, among SERVICES."""
    certs: str | None = None
    """This host's certificate folder (ca.pem, <role>.pem/.key); None: <[security] certs>/<address>."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "services", tuple(self.services))
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"[[hosts]]: name must be a non-empty word, got {self.name!r}")
        if not isinstance(self.address, str) or not self.address or "/" in self.address or " " in self.address:
            raise ValueError(f"[[hosts]] {self.name}: address must be a host name or IP address, got {self.address!r}")
        for service in self.services:
            if service not in SERVICES:
                raise ValueError(f"[[hosts]] {self.name}: unknown service {service!r} (services: {', '.join(SERVICES)}; "
                                 "actors are placed with [[actors]] host = ...)")
        if self.certs is not None and (not isinstance(self.certs, str) or not self.certs):
            raise ValueError(f"[[hosts]] {self.name}: certs must be a folder")

    @property
    def url_address(self) -> str:
        """The address as it goes into an endpoint (an IPv6 address in brackets)."""
        try:
            return f"[{self.address}]" if ipaddress.ip_address(self.address).version == 6 else self.address
        except ValueError:
            return self.address


def host_from_table(table: dict) -> Host:
    known = {f.name for f in fields(Host)}
    unknown = set(table) - known
    if unknown:
        raise ValueError(f"[[hosts]]: unknown setting {sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
    return Host(**table)


def check_placement(hosts: tuple[Host, ...], enabled: dict[str, bool], actor_hosts: list[str | None]) -> None:
    """Every enabled service on exactly one host, every actor group on a named host; ValueError otherwise."""
    names = [h.name for h in hosts]
    if len(set(names)) != len(names):
        raise ValueError(f"[[hosts]]: host names must be distinct, got {names}")
    for service in SERVICES:
        placed = [h.name for h in hosts if service in h.services]
        if len(placed) > 1:
            raise ValueError(f"{service} is placed on {' and '.join(placed)}: one host runs it")
        if enabled.get(service, False) and not placed:
            raise ValueError(f"{service} is on no host: add it to one host's services (or turn it off)")
    for host in actor_hosts:
        if host is None:
            raise ValueError("[[actors]]: with [[hosts]] every actor group names its host (host = \"...\")")
        if host not in names:
            raise ValueError(f"[[actors]]: host {host!r} is not one of the [[hosts]] ({', '.join(names)})")


def host_named(hosts: tuple[Host, ...], name: str) -> Host:
    for host in hosts:
        if host.name == name:
            return host
    raise ValueError(f"--host {name!r} is not one of the config's [[hosts]] ({', '.join(h.name for h in hosts)})")


def host_of(hosts: tuple[Host, ...], service: str) -> Host | None:
    """The host a service is placed on, or None."""
    return next((h for h in hosts if service in h.services), None)
