"""What storage does with episodes it must refuse, and the bounds on what a partial episode may hold.

A real storage service on a thread and a client session over loopback Zenoh (tests/inprocess.py);
each test publishes raw episode messages as an actor (or a hostile peer) would and watches the acks.
"""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from tests import samples
from tests.cluster import wait_for
from tests.inprocess import RunningStorage, running_storage
from wire import codec
from wire.bus import put_data
from wire.keys import Keys
from wire.messages import Ack, AckStatus, EndReason

NS = "refusals"
ACTOR = "actor-0"  # samples.start's actor


class Probe:
    """Publishes one actor's episode messages and collects the acks storage sends back."""

    def __init__(self, running: RunningStorage) -> None:
        self.session = running.session
        self.service = running.service
        self.keys = Keys(NS)
        self._acks = self.session.declare_subscriber(self.keys.acks_for(ACTOR), zenoh.handlers.FifoChannel(1024))
        self.acks: dict[str, list[Ack]] = {}

    def start(self, msg):
        put_data(self.session, self.keys.episode_start(ACTOR, msg.episode_id), codec.encode(msg))

    def batch(self, msg):
        put_data(self.session, self.keys.episode_steps(ACTOR, msg.episode_id, msg.batch_index), codec.encode(msg))

    def end(self, msg):
        put_data(self.session, self.keys.episode_end(ACTOR, msg.episode_id), codec.encode(msg))

    def episode(self, eid: str, n_batches: int = 3):
        self.start(samples.start(eid=eid))
        for i in range(n_batches):
            self.batch(samples.batch(eid=eid, first_step=4 * i, n=4, last=i == n_batches - 1))
        self.end(samples.end(eid=eid, num_steps=4 * n_batches, num_batches=n_batches))

    def _drain(self) -> None:
        while (sample := self._acks.try_recv()) is not None:
            ack = codec.decode(sample.payload.to_bytes())
            self.acks.setdefault(ack.episode_id, []).append(ack)

    def ack(self, eid: str, timeout_s: float = 10.0) -> Ack:
        def got():
            self._drain()
            return self.acks.get(eid, [None])[-1]
        return wait_for(got, timeout_s, f"an ack for {eid}", interval_s=0.01)

    def status(self) -> dict:
        return self.service.status()


@pytest.fixture
def probe(tmp_path, port, request):
    changes = getattr(request, "param", {})
    with running_storage(tmp_path / "nes", port, NS, **changes) as running:
        yield Probe(running)


def _rows(probe: Probe) -> dict[str, tuple]:
    result = probe.service.metadata.query("SELECT episode_id, complete, num_steps FROM episodes")
    return {r[0]: (bool(r[1]), r[2]) for r in result.rows}


# --- a rejected batch after an accepted start ----------------------------------------------------------


def test_rejected_batch_ends_in_a_rejected_ack_naming_it_and_later_batches_are_still_checked(probe):
    eid = samples.episode_id(100)
    probe.start(samples.start(eid=eid))
    probe.batch(samples.batch(eid=eid, first_step=0))
    probe.batch(samples.batch(eid=eid, first_step=4, action=samples.batch().action[:, :6]))  # 6 wide, start says 7
    probe.batch(samples.batch(eid=eid, first_step=8, last=True, action=samples.batch().action[:, :5]))
    probe.end(samples.end(eid=eid, num_steps=12, num_batches=3))
    ack = probe.ack(eid)
    assert ack.status == AckStatus.REJECTED
    assert "batch 1" in ack.detail and "batch 2" in ack.detail and "action" in ack.detail
    assert eid not in _rows(probe) and probe.status()["partial_episodes"] == 0
    assert probe.status()["episodes_rejected"] == 1


def test_a_refused_batch_leaves_the_start_so_a_good_copy_still_completes_it(probe):
    eid = samples.episode_id(101)
    probe.start(samples.start(eid=eid))
    probe.batch(samples.batch(eid=eid, first_step=0, action=samples.batch().action[:, :6]))  # refused
    probe.batch(samples.batch(eid=eid, first_step=4, last=True))
    wait_for(lambda: probe.status().get("rejected", 0) >= 1, 10, "the bad batch to be refused")
    probe.batch(samples.batch(eid=eid, first_step=0))  # the real batch 0 (a resend)
    probe.end(samples.end(eid=eid, num_steps=8, num_batches=2))
    assert probe.ack(eid).status == AckStatus.STORED
    assert _rows(probe)[eid] == (True, 8)


def test_a_start_arriving_after_a_bad_batch_is_kept(probe):
    eid = samples.episode_id(102)
    probe.batch(samples.batch(eid=eid, first_step=0, action=samples.batch().action[:, :6]))
    wait_for(lambda: probe.status()["partial_episodes"] == 1, 10, "the batch to be held")
    probe.start(samples.start(eid=eid))  # the batch does not match it: the batch goes, the start stays
    probe.end(samples.end(eid=eid, num_steps=4, num_batches=1))
    ack = probe.ack(eid)
    assert ack.status == AckStatus.REJECTED and "batch 0" in ack.detail


def test_an_end_that_disagrees_with_its_batches_is_rejected(probe):
    eid = samples.episode_id(103)
    probe.start(samples.start(eid=eid))
    probe.batch(samples.batch(eid=eid, first_step=0, last=True))
    probe.end(samples.end(eid=eid, num_steps=9, num_batches=1))
    ack = probe.ack(eid)
    assert ack.status == AckStatus.REJECTED and "num_steps" in ack.detail
    probe.episode(samples.episode_id(104))  # the service goes on
    assert probe.ack(samples.episode_id(104)).status == AckStatus.STORED


# --- zero-step episodes --------------------------------------------------------------------------------


def test_a_zero_step_episode_is_rejected_never_complete(probe):
    eid = samples.episode_id(110)
    probe.start(samples.start(eid=eid))
    probe.end(samples.end(eid=eid, num_steps=0, num_batches=0))
    ack = probe.ack(eid)
    assert ack.status == AckStatus.REJECTED and "no time steps" in ack.detail
    assert eid not in _rows(probe)


def test_a_zero_step_aborted_episode_is_stored_incomplete(probe):
    eid = samples.episode_id(111)  # an actor killed right after its start: its spool seals it aborted
    probe.start(samples.start(eid=eid))
    probe.end(samples.end(eid=eid, num_steps=0, num_batches=0, end_reason=EndReason.ABORTED))
    assert probe.ack(eid).status == AckStatus.STORED
    assert _rows(probe)[eid] == (False, 0)


# --- bounds on partial episodes ------------------------------------------------------------------------

BATCH_BYTES = len(codec.encode(samples.batch()))


@pytest.mark.parametrize("probe", [{"max_episode_bytes": 2 * BATCH_BYTES + 100,
                                    "max_partial_bytes": 8 * BATCH_BYTES}], indirect=True)
def test_an_episode_over_its_byte_cap_is_rejected_and_freed(probe):
    eid = samples.episode_id(120)
    probe.start(samples.start(eid=eid))
    for i in range(3):  # the third would take it over its cap: refused, not held
        probe.batch(samples.batch(eid=eid, first_step=4 * i, last=i == 2))
    wait_for(lambda: probe.status().get("rejected", 0) == 1, 10, "the third batch to be refused")
    assert probe.status()["partial_bytes"] == 2 * BATCH_BYTES
    probe.end(samples.end(eid=eid, num_steps=12, num_batches=3))
    ack = probe.ack(eid)
    assert ack.status == AckStatus.REJECTED and "max_episode_bytes" in ack.detail
    assert probe.status()["partial_bytes"] == 0
    for i in range(3, 30):  # the rest of it is not held either
        probe.batch(samples.batch(eid=eid, first_step=4 * i))
    probe.episode(samples.episode_id(121), n_batches=2)
    assert probe.ack(samples.episode_id(121)).status == AckStatus.STORED
    assert probe.status()["partial_bytes"] <= 2 * BATCH_BYTES + 100


@pytest.mark.parametrize("probe", [{"max_episode_bytes": 3 * BATCH_BYTES,
                                    "max_partial_bytes": 4 * BATCH_BYTES}], indirect=True)
def test_partial_bytes_across_episodes_are_capped_by_recording_the_oldest_incomplete(probe):
    ids = [samples.episode_id(130 + i) for i in range(4)]
    for eid in ids:  # four episodes of two batches each, none ended: 8 batches against a cap of 4
        probe.start(samples.start(eid=eid))
        for i in range(2):
            probe.batch(samples.batch(eid=eid, first_step=4 * i))
    # `received` counts a message as it is taken, before its evictions are recorded: wait for the rows too
    wait_for(lambda: probe.status().get("received", 0) >= 12 and len(_rows(probe)) >= 2, 10, "every message handled")
    status = probe.status()
    assert status["partial_bytes"] <= 4 * BATCH_BYTES
    assert status["evicted_partials"] >= 2
    rows = _rows(probe)
    assert rows[ids[0]] == (False, None) and rows[ids[1]] == (False, None)  # the oldest, recorded incomplete
    probe.episode(ids[0])  # a resend completes an evicted episode
    assert probe.ack(ids[0]).status == AckStatus.STORED and _rows(probe)[ids[0]] == (True, 12)


def test_an_end_declaring_a_million_batches_is_rejected_and_costs_nothing_later(probe):
    bad = samples.episode_id(140)
    probe.start(samples.start(eid=bad, max_steps=1_000_000))
    probe.end(samples.end(eid=bad, num_steps=1_000_000, num_batches=1_000_000))
    ack = probe.ack(bad)
    assert ack.status == AckStatus.REJECTED and "max_batches_per_episode" in ack.detail
    for i in range(300):  # its batches keep coming
        probe.batch(samples.batch(eid=bad, first_step=4 * i))
    good = samples.episode_id(141)
    began = time.monotonic()
    probe.episode(good)
    assert probe.ack(good).status == AckStatus.STORED
    assert time.monotonic() - began < 5.0


@pytest.mark.parametrize("probe", [{"max_batches_per_episode": 1_000_000}], indirect=True)
def test_every_held_batch_cost_is_independent_of_the_declared_count(probe):
    eid = samples.episode_id(150)  # within a raised cap: 10^6 declared, then batches trickle in
    probe.start(samples.start(eid=eid, max_steps=1_000_000))
    probe.end(samples.end(eid=eid, num_steps=1_000_000, num_batches=1_000_000))
    began = time.monotonic()
    for i in range(500):
        probe.batch(samples.batch(eid=eid, first_step=4 * i))
    good = samples.episode_id(151)
    probe.episode(good)
    assert probe.ack(good).status == AckStatus.STORED
    assert time.monotonic() - began < 10.0
    assert probe.status()["partial_episodes"] == 1


def test_limits_are_validated():
    from storage_service.config import StorageConfig
    from wire.bus import BusConfig

    bus = BusConfig.loopback(7447)
    with pytest.raises(ValueError, match="max_episode_bytes"):
        StorageConfig(bus=bus, max_episode_bytes=10, max_partial_bytes=5)
    with pytest.raises(ValueError, match="max_batches_per_episode"):
        StorageConfig(bus=bus, max_batches_per_episode=0)


def test_the_inbox_is_bounded_by_bytes_but_always_admits_one_message():
    from storage_service.service import Inbox

    inbox = Inbox(max_items=100, max_bytes=1000)
    inbox.put("k", b"x" * 5000)  # an empty inbox takes a message of any size
    admitted = threading.Event()
    t = threading.Thread(target=lambda: (inbox.put("k", b"y" * 10), admitted.set()))
    t.start()
    assert not admitted.wait(0.3) and inbox.nbytes == 5000  # the publisher waits: back-pressure
    assert inbox.get(1.0) == ("k", b"x" * 5000)
    assert admitted.wait(5) and inbox.get(1.0) == ("k", b"y" * 10) and inbox.nbytes == 0
    assert inbox.get(0.05) is None
    t.join(5)
