"""Service configs refuse bad values at construction, naming what is wrong."""

from __future__ import annotations

import pytest

from actors.config import ActorConfig
from storage_service.config import StorageConfig
from wire.bus import BusConfig
from wire.errors import WireError

BUS = BusConfig.loopback(7447)


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"actor_id": "a/b"}, "actor_id"),
        ({"episodes": -1}, "episodes"),
        ({"batch_steps": 0}, "batch_steps"),
        ({"cameras": ("ceiling",)}, "unknown cameras"),
        ({"resend_after_s": 0}, "resend_after_s"),
    ],
)
def test_actor_config_validation(changes, match):
    with pytest.raises((ValueError, WireError), match=match):
        ActorConfig(bus=BUS, **changes)


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"storage_id": "*"}, "storage_id"),
        ({"db_url": "mysql://x"}, "db_url"),
        ({"commit_threads": 0}, "commit_threads"),
        ({"queue_size": 0}, "queue_size"),
        ({"incomplete_after_s": -1}, "incomplete_after_s"),
    ],
)
def test_storage_config_validation(changes, match):
    with pytest.raises((ValueError, WireError), match=match):
        StorageConfig(bus=BUS, **changes)


def test_defaults_are_valid_and_paths_typed(tmp_path):
    actor = ActorConfig(bus=BUS, spool_dir=str(tmp_path), episodes=None)
    storage = StorageConfig(bus=BUS, data_dir=str(tmp_path))
    assert actor.spool_dir == tmp_path and storage.episodes_dir == tmp_path / "episodes"
