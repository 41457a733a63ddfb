"""An episode id, once stored, is never overwritten by a different episode (issue 15, item 2).

A real storage service on a thread (tests/inprocess.py) and two more Zenoh sessions over loopback: the
real actor's and a hostile peer's, both putting under the real actor's keys (no certificates here, so
nothing tells them apart but what they send). The rule: the first episode stored under an id stands;
the same messages again earn `duplicate`, anything else `rejected` naming the conflict, never
`duplicate` (on which an actor would delete its copy).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import zenoh

from tests import samples
from tests.cluster import wait_for
from tests.inprocess import running_storage
from wire import codec
from wire.bus import BusConfig, open_session, put_data
from wire.keys import Keys
from wire.messages import Ack, AckStatus, EndReason, EpisodeStart, StepBatch

NS = "conflicts"
ACTOR = "actor-0"  # samples.start's actor
KEYS = Keys(NS)


class Sender:
    """One session putting episode messages under ACTOR's keys."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session

    def put(self, msg) -> bytes:
        payload = codec.encode(msg)
        if isinstance(msg, EpisodeStart):
            key = KEYS.episode_start(ACTOR, msg.episode_id)
        elif isinstance(msg, StepBatch):
            key = KEYS.episode_steps(ACTOR, msg.episode_id, msg.batch_index)
        else:
            key = KEYS.episode_end(ACTOR, msg.episode_id)
        put_data(self.session, key, payload)
        return payload


def real_episode(eid: str, n_batches: int = 3) -> list:
    """The real actor's episode: 4 steps a batch, 12 by default."""
    batches = [samples.batch(eid=eid, first_step=4 * i, n=4, last=i == n_batches - 1) for i in range(n_batches)]
    return [samples.start(eid=eid), *batches, samples.end(eid=eid, num_steps=4 * n_batches, num_batches=n_batches)]


def forged_episode(eid: str) -> list:
    """A short "successful" episode under the same id: the real start copied off the bus, one made-up batch."""
    return [samples.start(eid=eid), samples.batch(eid=eid, first_step=0, n=2, last=True, seed=99),
            samples.end(eid=eid, num_steps=2, num_batches=1, env_success=True, total_reward=100.0)]


def content_sha256(messages: list) -> str:
    """What storage's assembler computes for an episode sent as `messages` (start, batches, end)."""
    return hashlib.sha256(b"".join(hashlib.sha256(codec.encode(m)).digest() for m in messages)).hexdigest()


class Acks:
    """Every ack storage sends to ACTOR, as (episode id -> acks in order)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._sub = session.declare_subscriber(KEYS.acks_for(ACTOR), zenoh.handlers.FifoChannel(1024))
        self.by_episode: dict[str, list[Ack]] = {}

    def _drain(self) -> None:
        while (sample := self._sub.try_recv()) is not None:
            ack = codec.decode(sample.payload.to_bytes())
            self.by_episode.setdefault(ack.episode_id, []).append(ack)

    def nth(self, eid: str, n: int, timeout_s: float = 10.0) -> Ack:
        def got():
            self._drain()
            acks = self.by_episode.get(eid, [])
            return acks[n - 1] if len(acks) >= n else None
        return wait_for(got, timeout_s, f"ack {n} for {eid}", interval_s=0.01)


@pytest.fixture
def store(tmp_path, port):
    with running_storage(tmp_path / "nes", port, NS) as running, \
            open_session(BusConfig.loopback(port, listen=False, namespace=NS)) as forger_session:
        yield running, Sender(running.session), Sender(forger_session), Acks(running.session)


def _row(running, eid: str) -> tuple:
    rows = running.metadata.query("SELECT complete, num_steps, end_reason, content_sha256, file_path FROM episodes "
                                  "WHERE episode_id = ?", (eid,)).rows
    assert len(rows) == 1
    return rows[0]


def _file_sha256(running, eid: str) -> str:
    return hashlib.sha256((Path(running.config.data_dir) / _row(running, eid)[4]).read_bytes()).hexdigest()


def test_a_forged_short_episode_after_the_real_one_is_rejected_and_the_real_one_kept(store):
    running, actor, forger, acks = store
    eid = samples.episode_id(500)
    real = real_episode(eid)
    for msg in real:
        actor.put(msg)
    assert acks.nth(eid, 1).status == AckStatus.STORED
    before = _file_sha256(running, eid)
    for msg in forged_episode(eid):
        forger.put(msg)
    ack = acks.nth(eid, 2)
    assert ack.status == AckStatus.REJECTED and "conflict" in ack.detail and "stands" in ack.detail
    assert _row(running, eid)[:4] == (True, 12, "time_limit", content_sha256(real))
    assert _file_sha256(running, eid) == before
    assert running.service.status()["conflicts"] == 1


def test_a_forged_episode_stored_first_stands_and_the_real_actor_is_told_rejected_not_duplicate(store):
    running, actor, forger, acks = store
    eid = samples.episode_id(501)
    forged = forged_episode(eid)
    for msg in forged:
        forger.put(msg)
    assert acks.nth(eid, 1).status == AckStatus.STORED  # first complete episode under the id: stored
    for msg in real_episode(eid):
        actor.put(msg)
    ack = acks.nth(eid, 2)
    assert ack.status == AckStatus.REJECTED and "conflict" in ack.detail  # the actor keeps its copy
    assert not any(a.status == AckStatus.DUPLICATE for a in acks.by_episode[eid])
    assert _row(running, eid)[3] == content_sha256(forged)


def test_a_byte_identical_resend_is_a_duplicate_even_after_a_restart(tmp_path, port):
    eid = samples.episode_id(502)
    real = real_episode(eid)
    for attempt, expected in enumerate((AckStatus.STORED, AckStatus.DUPLICATE, AckStatus.REJECTED)):
        # a fresh storage each time: the digest is read back from the database, not from memory
        with running_storage(tmp_path / "nes", port, NS) as running:
            acks, sender = Acks(running.session), Sender(running.session)
            for msg in (real if attempt < 2 else forged_episode(eid)):
                sender.put(msg)
            assert acks.nth(eid, 1).status == expected
            assert _row(running, eid)[:2] == (True, 12)


def test_a_different_start_or_batch_within_an_episode_is_refused_and_the_first_copy_completes(store):
    running, actor, forger, acks = store
    eid = samples.episode_id(503)
    real = real_episode(eid)
    actor.put(real[0])
    actor.put(real[1])
    wait_for(lambda: running.service.status()["partial_episodes"] == 1, 10, "the real start and batch 0 to be held")
    forger.put(samples.start(eid=eid, task="reach"))  # another start
    forger.put(samples.batch(eid=eid, first_step=0, n=4, seed=99))  # another batch 0
    wait_for(lambda: running.service.status()["rejected_by_reason"].get("conflict", 0) == 2, 10,
             "both forged messages refused as conflicts")
    for msg in real[2:]:
        actor.put(msg)
    assert acks.nth(eid, 1).status == AckStatus.STORED
    assert _row(running, eid)[:4] == (True, 12, "time_limit", content_sha256(real))


def test_made_up_data_never_completes_a_stored_aborted_episode(store):
    running, actor, forger, acks = store
    eid = samples.episode_id(504)
    aborted = [samples.start(eid=eid), samples.batch(eid=eid, first_step=0, n=4),
               samples.end(eid=eid, num_steps=4, num_batches=1, end_reason=EndReason.ABORTED, env_success=False)]
    for msg in aborted:
        actor.put(msg)
    assert acks.nth(eid, 1).status == AckStatus.STORED
    for msg in real_episode(eid):  # a whole, "complete" episode under the aborted one's id
        forger.put(msg)
    ack = acks.nth(eid, 2)
    assert ack.status == AckStatus.REJECTED and "conflict" in ack.detail
    assert _row(running, eid)[:4] == (False, 4, "aborted", content_sha256(aborted))


def test_without_certificates_the_writer_is_recorded_unverified(store):
    running, actor, _, acks = store
    eid = samples.episode_id(505)
    for msg in real_episode(eid):
        actor.put(msg)
    assert acks.nth(eid, 1).status == AckStatus.STORED
    assert running.metadata.query("SELECT writer_role FROM episodes").rows == [("unverified",)]
