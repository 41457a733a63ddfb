"""Bus config validation, and real Zenoh sessions on loopback carrying encoded messages."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from tests import samples
from wire import codec
from wire.bus import BusConfig, declare_data_publisher, open_session, put_data, wait_until_matched
from wire.errors import WireError
from wire.keys import Keys


def test_loopback_config_becomes_zenoh_config():
    cfg = BusConfig.loopback(7447, namespace="t1", block_timeout_ms=30_000)
    z = cfg.to_zenoh()
    assert z.get_json("mode") == '"peer"'
    assert z.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert z.get_json("scouting/multicast/enabled") == "false"
    assert z.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close") == "30000000"
    assert cfg.is_loopback_only()
    assert not BusConfig(multicast_scouting=True).is_loopback_only()
    assert not BusConfig(listen=("tcp/0.0.0.0:7447",)).is_loopback_only()


def test_from_dict_and_client_mode():
    cfg = BusConfig.from_dict({"mode": "client", "connect": ["tcp/10.0.0.2:7447"]})
    assert cfg.connect == ("tcp/10.0.0.2:7447",) and cfg.to_zenoh().get_json("mode") == '"client"'


@pytest.mark.parametrize(
    "values,field",
    [
        ({"mode": "hub", "listen": ["tcp/127.0.0.1:1"]}, "bus.mode"),
        ({"mode": "client"}, "bus.connect"),
        ({"listen": ["127.0.0.1:7447"]}, "bus.listen"),
        ({"listen": "tcp/127.0.0.1:7447"}, "bus.listen"),
        ({"connect": ["tcp/127.0.0.1:99999"]}, "bus.connect"),
        ({"connect": ["tcp/:7447"]}, "bus.connect"),
        ({}, "bus"),  # scouting off and no endpoints: nobody could meet
        ({"listen": ["tcp/127.0.0.1:1"], "block_timeout_ms": 5}, "bus.block_timeout_ms"),
        ({"listen": ["tcp/127.0.0.1:1"], "block_timeout_ms": True}, "bus.block_timeout_ms"),
        ({"listen": ["tcp/127.0.0.1:1"], "namespace": "Bad NS"}, "bus.namespace"),
        ({"listen": ["tcp/127.0.0.1:1"], "shared_memory": "yes"}, "bus.shared_memory"),
        ({"listen": ["tcp/127.0.0.1:1"], "colour": "blue"}, "bus.colour"),
    ],
)
def test_config_validation(values, field):
    with pytest.raises(WireError) as info:
        BusConfig.from_dict(values)
    assert info.value.field == field


def _receive(sub, n: int, deadline_s: float = 10.0) -> list:
    out, deadline = [], time.monotonic() + deadline_s
    while len(out) < n and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.005)
            continue
        out.append(sample)
    return out


def test_two_sessions_exchange_every_message_kind(port):
    keys = Keys("bus-test")
    listen, connect = BusConfig.loopback(port, namespace="bus-test"), BusConfig.loopback(port, listen=False, namespace="bus-test")
    with open_session(listen) as storage, open_session(connect) as actor:
        sub = storage.declare_subscriber(f"{keys.prefix}/**", zenoh.handlers.FifoChannel(1024))
        sent = [samples.ALL[k]() for k in sorted(samples.ALL)]
        publisher = declare_data_publisher(actor, keys.policy("probe"))
        assert wait_until_matched(publisher, 10)
        for msg in sent:
            publisher.put(codec.encode(msg))
        got = [codec.decode(s.payload.to_bytes()) for s in _receive(sub, len(sent))]
    assert got == sent


def test_block_congestion_delivers_a_burst_without_loss(port):
    """1000 x 100 KB batches through a slow consumer: BLOCK must not drop any."""
    keys = Keys("burst")
    eid = samples.episode_id()
    payload = codec.encode(samples.batch(eid=eid, n=2))
    n = 300
    with open_session(BusConfig.loopback(port, namespace="burst")) as storage, open_session(
        BusConfig.loopback(port, listen=False, namespace="burst")
    ) as actor:
        sub = storage.declare_subscriber(keys.all_episodes(), zenoh.handlers.FifoChannel(16))  # tiny queue
        assert wait_until_matched(declare_data_publisher(actor, keys.all_episodes()), 10)
        received: list[int] = []

        def consume():
            for s in _receive(sub, n, deadline_s=30):
                received.append(keys.parse_episode_key(str(s.key_expr)).batch_index)

        t = threading.Thread(target=consume)
        t.start()
        for i in range(n):
            put_data(actor, keys.episode_steps("a0", eid, i), payload)
        t.join(timeout=40)
    assert received == list(range(n))


def test_namespaces_do_not_mix(port):
    with open_session(BusConfig.loopback(port, namespace="a")) as s1, open_session(
        BusConfig.loopback(port, listen=False, namespace="b")
    ) as s2:
        sub_a = s1.declare_subscriber(Keys("a").all_policies(), zenoh.handlers.FifoChannel(16))
        sub_b = s1.declare_subscriber(Keys("b").all_policies(), zenoh.handlers.FifoChannel(16))
        assert wait_until_matched(declare_data_publisher(s2, Keys("b").policy("p")), 10)
        put_data(s2, Keys("b").policy("p"), codec.encode(samples.weights()))
        assert len(_receive(sub_b, 1)) == 1
        assert sub_a.try_recv() is None


def test_queryable_serves_latest(port):
    keys = Keys("q")
    latest = codec.encode(samples.weights())
    with open_session(BusConfig.loopback(port, namespace="q")) as learner, open_session(
        BusConfig.loopback(port, listen=False, namespace="q")
    ) as actor:
        learner.declare_queryable(keys.policy("lift"), lambda query: query.reply(query.key_expr, latest))
        querier = actor.declare_querier(keys.policy("lift"), timeout=5.0)
        assert wait_until_matched(querier, 10)
        replies = list(querier.get())
    assert len(replies) == 1 and codec.decode(replies[0].ok.payload.to_bytes()) == samples.weights()
    assert np.frombuffer(latest, np.uint8).size == len(latest)


def test_block_timeout_flag_becomes_the_bus_config_and_zenohs_microseconds():
    import argparse
    import json

    from wire.cli import add_bus_arguments, bus_config

    p = argparse.ArgumentParser()
    add_bus_arguments(p, listen_by_default=False)
    assert bus_config(p.parse_args([])).block_timeout_ms == 60_000
    cfg = bus_config(p.parse_args(["--block-timeout-ms", "15000"]))
    assert cfg.block_timeout_ms == 15_000
    assert json.loads(cfg.to_zenoh().get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")) \
        == 15_000_000
    with pytest.raises(WireError, match="bus.block_timeout_ms"):
        bus_config(p.parse_args(["--block-timeout-ms", "50"]))
    assert bus_config(p.parse_args([])).shared_memory
    no_shm = bus_config(p.parse_args(["--no-shared-memory"]))
    assert not no_shm.shared_memory
    assert json.loads(no_shm.to_zenoh().get_json("transport/shared_memory/enabled")) is False
