"""In-process testing layer: a real storage service on a thread and a second Zenoh session on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh

from actors.config import ActorConfig
from actors.service import ActorService
from storage_service.config import StorageConfig
from storage_service.metadata import MetadataStore
from storage_service.service import StorageService, open_store
from wire.bus import BusConfig, open_session
from wire.keys import Keys


@dataclass
class RunningStorage:
    config: StorageConfig
    service: StorageService
    metadata: MetadataStore
    session: zenoh.Session  # a client session (an actor's, a learner's, a tool's)
    client_bus: BusConfig

    def deliver(self, actor_id: str, episodes: int, *, policy: str = "expert", task: str = "reach",
                cameras: tuple[str, ...] = (), spool_dir: Path | None = None, mistakes=None,
                **actor_changes) -> ActorService:
        """Run a real actor on the client session until storage acknowledged all its episodes.
        `actor_changes`: other ActorConfig fields (e.g. intervention_rules)."""
        actor = ActorService(ActorConfig(bus=self.client_bus, actor_id=actor_id, task=task, policy=policy,
                                         episodes=episodes, cameras=cameras, mistakes=mistakes,
                                         spool_dir=spool_dir or self.config.data_dir.parent / "spool",
                                         drain_timeout_s=30, **actor_changes), self.session)
        try:
            assert actor.run(threading.Event()) == 0, "storage did not acknowledge every episode"
        finally:
            actor.close()
        return actor


def _wait_until_visible(session: zenoh.Session, keys: Keys, deadline_s: float) -> None:
    """Until the client sees storage's liveliness token (declared after its queryables), so a query
    sent right away is not lost before the declarations have propagated."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(f"{keys.prefix}/alive/storage/*", timeout=1.0)):
            return
    raise AssertionError("the client session never saw the storage service")


@contextmanager
def running_storage(data_dir: Path, port: int, namespace: str, **config_changes) -> Iterator[RunningStorage]:
    """`config_changes`: StorageConfig fields other than bus and data_dir (limits, timeouts)."""
    storage_bus = BusConfig.loopback(port, namespace=namespace)
    client_bus = BusConfig.loopback(port, listen=False, namespace=namespace)
    config = StorageConfig(bus=storage_bus, data_dir=data_dir, **config_changes)
    stop = threading.Event()
    with open_session(storage_bus) as storage_session, open_session(client_bus) as client_session:
        metadata = open_store(config)
        service = StorageService(config, storage_session, metadata)
        thread = threading.Thread(target=service.run, args=(stop,))
        thread.start()
        try:
            _wait_until_visible(client_session, Keys(namespace), deadline_s=10.0)
            yield RunningStorage(config, service, metadata, client_session, client_bus)
        finally:
            stop.set()
            thread.join(timeout=30)
            service.close()
            metadata.close()
