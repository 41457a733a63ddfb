"""Storage and an actor as threads in one process, over real Zenoh sessions on loopback."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from storage_service.client import NesReader
from tests.inprocess import running_storage
from wire import codec
from wire.keys import Keys
from wire.messages import Ack, RewardAnnotation, RewardModelRecord, RewardSketch
from wire.nes import NesClient, NesError


@pytest.fixture
def store(tmp_path, port):
    """A running storage service thread, with an actor that has delivered 2 reach episodes."""
    with running_storage(tmp_path / "nes", port, "inproc") as running:
        actor = running.deliver("a0", 2)
        yield running.config, running.session, actor


def test_python_api_returns_metadata_and_decoded_steps(store):
    config, _, actor = store
    with NesReader(config.data_dir) as nes:
        episodes = list(nes.episodes("SELECT episode_id FROM episodes WHERE task = ? ORDER BY start_time_ns", ["reach"]))
        assert len(episodes) == 2 and actor.acked == 2
        data = episodes[0].data()
        assert episodes[0].row.complete and episodes[0].row.num_steps == data.steps.num_steps
        assert data.start.episode_id == episodes[0].row.episode_id and data.end.end_reason in ("terminal", "time_limit")
        with pytest.raises(ValueError, match="episode_id"):
            list(nes.episodes("SELECT task FROM episodes"))


def test_queries_over_the_bus_are_read_only(store):
    _, session, _ = store
    nes = NesClient(session, Keys("inproc"))
    result = nes.query("SELECT policy_name, count(*) AS n FROM episodes GROUP BY policy_name")
    assert result.columns == ["policy_name", "n"] and result.rows == [("expert", 2)]
    for sql in ("DELETE FROM episodes", "UPDATE episodes SET complete = 0", "DROP TABLE episodes",
                "SELECT 1; DELETE FROM episodes"):
        with pytest.raises(NesError):
            nes.query(sql)
    assert nes.query("SELECT count(*) FROM episodes WHERE complete").rows == [(2,)]


def test_episodes_fetched_over_the_bus_equal_the_files(store):
    config, session, _ = store
    nes = NesClient(session, Keys("inproc"))
    with NesReader(config.data_dir) as local:
        for stored in local.episodes("SELECT episode_id FROM episodes"):
            remote = nes.fetch_episode(stored.row.episode_id)
            mine = stored.data()
            assert remote.start == mine.start and remote.steps == mine.steps
    with pytest.raises(NesError, match="no data file"):
        nes.fetch_episode(uuid.uuid4().hex)
    with pytest.raises(ValueError):
        nes.fetch_episode("../../etc/passwd")


def test_reward_records_over_the_bus(store):
    config, session, _ = store
    nes = NesClient(session, Keys("inproc"))
    eid, steps = nes.query("SELECT episode_id, num_steps FROM episodes ORDER BY start_time_ns LIMIT 1").rows[0]
    sketch = RewardSketch(uuid.uuid4().hex, eid, "alice", "reach", np.linspace(0, 1, steps, dtype=np.float32))
    assert nes.record(sketch) == "stored"
    assert nes.record(sketch) == "duplicate"  # a retry after a lost reply stores nothing new
    with pytest.raises(NesError, match="values"):  # wrong length for the episode
        nes.record(RewardSketch(uuid.uuid4().hex, eid, "bob", "reach", np.zeros(3, np.float32)))
    with pytest.raises(NesError, match="no reward model"):
        nes.record(RewardAnnotation(eid, "reach", 1, np.zeros(steps, np.float32)))
    assert nes.record(RewardModelRecord("reach", 1, 1, '{"spearman": 0.9}')) == "stored"
    assert nes.record(RewardAnnotation(eid, "reach", 1, np.full(steps, 0.5, np.float32))) == "stored"
    assert nes.record(RewardAnnotation(eid, "reach", 1, np.full(steps, 0.5, np.float32))) == "duplicate"
    for payload in (b"", b"garbage", codec.encode(Ack(eid, "stored"))):
        replies = list(session.get(Keys("inproc").nes_record(), payload=payload, timeout=5.0))
        assert replies and replies[0].err is not None
    with NesReader(config.data_dir) as local:
        assert [s.annotator for s in local.metadata.sketches(eid)] == ["alice"]
        assert local.metadata.annotation(eid, "reach", 1).tolist() == [0.5] * steps


def test_malformed_query_requests_get_an_error_reply(store):
    _, session, _ = store
    key = Keys("inproc").nes_query()
    for payload in (b"not json", b"[]", b'{"sql": 5}', b'{"sql": "SELECT 1", "max_rows": 0}'):
        replies = list(session.get(key, payload=payload, timeout=5.0))
        assert len(replies) == 1 and replies[0].err is not None, payload
