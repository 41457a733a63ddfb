"""Episode assembly from messages in any order, with resends and gaps."""

from __future__ import annotations

import pytest

from storage_service.assembler import EpisodeAssembler, EpisodeRejected, PartialLimits
from tests import samples
from wire.errors import WireError
from wire.messages import EndReason


def _messages(eid, n_batches=3, end_reason=EndReason.TIME_LIMIT):
    start = samples.start(eid=eid)
    batches = [samples.batch(eid=eid, first_step=4 * i, n=4, last=i == n_batches - 1) for i in range(n_batches)]
    end = samples.end(eid=eid, num_steps=4 * n_batches, num_batches=n_batches, end_reason=end_reason)
    return start, batches, end


def test_in_order_episode_is_ready_at_its_end():
    a, eid = EpisodeAssembler(), samples.episode_id(1)
    start, batches, end = _messages(eid)
    assert a.add("actor-0", start) is None
    assert all(a.add("actor-0", b) is None for b in batches)
    ready = a.add("actor-0", end)
    assert ready.complete and ready.batches == tuple(batches) and len(a) == 0


def test_out_of_order_and_resent_messages():
    a, eid = EpisodeAssembler(), samples.episode_id(2)
    start, batches, end = _messages(eid)
    assert a.add("actor-0", batches[2]) is None
    assert a.add("actor-0", end) is None  # start and batches missing
    assert a.add("actor-0", batches[0]) is None
    assert a.add("actor-0", batches[0]) is None  # resent
    assert a.add("actor-0", start) is None
    ready = a.add("actor-0", batches[1])
    assert ready.complete and [b.batch_index for b in ready.batches] == [0, 1, 2]


def test_aborted_end_is_never_complete():
    a, eid = EpisodeAssembler(), samples.episode_id(3)
    start, batches, _ = _messages(eid)
    a.add("actor-0", start)
    a.add("actor-0", batches[0])
    aborted = samples.end(eid=eid, num_steps=4, num_batches=1, end_reason=EndReason.ABORTED)
    ready = a.add("actor-0", aborted)
    assert ready is not None and not ready.complete


def test_end_must_agree_with_batches():
    a, eid = EpisodeAssembler(), samples.episode_id(4)
    start, batches, _ = _messages(eid, n_batches=2)
    a.add("actor-0", start)
    a.add("actor-0", batches[0])
    a.add("actor-0", batches[1])
    with pytest.raises(WireError) as info:
        a.add("actor-0", samples.end(eid=eid, num_steps=9, num_batches=2))
    assert info.value.field == "num_steps"


def test_an_episode_belongs_to_one_actor():
    a, eid = EpisodeAssembler(), samples.episode_id(5)
    a.add("actor-0", samples.start(eid=eid))
    with pytest.raises(WireError):
        a.add("actor-1", samples.batch(eid=eid))
    with pytest.raises(WireError):
        EpisodeAssembler().add("actor-9", samples.start(eid=eid))  # start names actor-0


def test_batch_not_matching_start_is_refused():
    a, eid = EpisodeAssembler(), samples.episode_id(6)
    a.add("actor-0", samples.start(eid=eid, action_dim=6))
    with pytest.raises(WireError) as info:
        a.add("actor-0", samples.batch(eid=eid))
    assert info.value.field == "action"


def test_stale_partials_expire_oldest_first():
    now = [0.0]
    a = EpisodeAssembler(max_partials=2, clock=lambda: now[0])
    for i in range(4):
        now[0] = float(i)
        a.add("actor-0", samples.start(eid=samples.episode_id(10 + i)))
    expired = a.stale(older_than_s=100)  # none is old, but two exceed capacity
    assert [p.episode_id for p in expired] == [samples.episode_id(10), samples.episode_id(11)]
    now[0] = 200.0
    assert len(a.stale(older_than_s=100)) == 2 and len(a) == 0


def test_a_refused_batch_keeps_the_start_and_a_good_copy_completes_the_episode():
    a, eid = EpisodeAssembler(), samples.episode_id(20)
    start, batches, end = _messages(eid, n_batches=2)
    a.add("actor-0", start)
    with pytest.raises(WireError) as info:
        a.add("actor-0", samples.batch(eid=eid, first_step=0, action=batches[0].action[:, :6]))
    assert not isinstance(info.value, EpisodeRejected) and eid in a
    a.add("actor-0", batches[1])
    a.add("actor-0", batches[0])
    ready = a.add("actor-0", end)
    assert ready is not None and ready.complete and len(a) == 0 and a.nbytes == 0


def test_an_end_with_only_refused_batches_missing_rejects_the_episode():
    a, eid = EpisodeAssembler(), samples.episode_id(21)
    start, batches, end = _messages(eid, n_batches=2)
    a.add("actor-0", start)
    a.add("actor-0", batches[0], 100)
    with pytest.raises(WireError):
        a.add("actor-0", samples.batch(eid=eid, first_step=4, last=True, action=batches[1].action[:, :6]))
    with pytest.raises(EpisodeRejected, match="batch 1 refused"):
        a.add("actor-0", end)
    assert eid not in a and a.nbytes == 0


def test_batches_beyond_the_end_or_the_cap_are_refused_and_too_many_declared_rejected():
    a, eid = EpisodeAssembler(limits=PartialLimits(max_batches=8)), samples.episode_id(22)
    a.add("actor-0", samples.start(eid=eid))
    with pytest.raises(WireError, match="max_batches_per_episode"):
        a.add("actor-0", samples.batch(eid=eid, first_step=32))  # index 8
    a.add("actor-0", samples.end(eid=eid, num_steps=8, num_batches=2))
    with pytest.raises(WireError, match="beyond the end"):
        a.add("actor-0", samples.batch(eid=eid, first_step=8))
    with pytest.raises(WireError, match="conflict"):  # a second, different end: refused alone, the first stands
        a.add("actor-0", samples.end(eid=eid, num_steps=36, num_batches=9))
    other = samples.episode_id(23)
    a.add("actor-0", samples.start(eid=other))
    with pytest.raises(EpisodeRejected, match="declares 9 batches"):
        a.add("actor-0", samples.end(eid=other, num_steps=36, num_batches=9))


def test_total_bytes_evict_the_quietest_partial_episodes():
    now = [0.0]
    a = EpisodeAssembler(limits=PartialLimits(max_episode_bytes=2048, max_total_bytes=4096), clock=lambda: now[0])
    for i in range(3):
        now[0] = float(i)
        a.add("actor-0", samples.batch(eid=samples.episode_id(30 + i)), 2000)
    assert a.nbytes <= 4096
    assert [p.episode_id for p in a.evicted()] == [samples.episode_id(30)]
    assert a.evicted() == [] and len(a) == 2
