"""Actors stop resending an episode storage rejected (issue 15, item 3): it becomes a dead letter.

A `rejected` Ack means storage can never store the episode from these bytes, so resending it is
pointless; before this, actors logged it and resent it forever. Now it is moved to the spool's dead/
folder with its reason, kept, counted in the actor's status, logged once, and not resent.
"""

from __future__ import annotations

import re

import pytest

from actors.spool import Spool
from tests import samples
from tests.cluster import Cluster, wait_for


def test_a_dead_letter_is_kept_with_its_reason_and_no_longer_pending(tmp_path):
    spool = Spool(tmp_path)
    eid = samples.episode_id(700)
    for msg in (samples.start(eid=eid), samples.batch(eid=eid, last=True), samples.end(eid=eid, num_steps=4, num_batches=1)):
        spool.append(msg)
    frames = spool.frames(eid)
    assert spool.dead_letter(eid, "episode rejected: too big")
    assert spool.pending() == [] and len(spool) == 0 and spool.dead_letters() == [eid]
    assert not spool.dead_letter(eid, "again")  # moved once
    assert (tmp_path / "dead" / f"{eid}.reason").read_text() == "episode rejected: too big\n"
    assert (tmp_path / "dead" / f"{eid}.ep").read_bytes() == b"".join(len(f).to_bytes(4, "little") + f for f in frames)
    assert Spool(tmp_path).recover() == [] and Spool(tmp_path).pending() == []  # a restart does not bring it back


@pytest.mark.slow
def test_an_actor_moves_rejected_episodes_aside_and_stops_resending_them(tmp_path):
    """Storage that takes at most 2 batches per episode rejects every 10-step-batch reach episode. The
    actor (resending after 3 s without an answer) gets one rejected Ack per episode, moves each to
    dead/, exits with nothing left in its spool, and storage sees each episode rejected exactly once."""
    c = Cluster(tmp_path)
    episodes = 2
    try:
        c.storage("--max-batches-per-episode", "2")
        actor = c.actor("a0", episodes, "--drain-timeout-s", "60")
        assert actor.wait(timeout=240) == 0, c.log("a0")[-3000:]
        spool = Spool(tmp_path / "spool" / "a0")
        assert spool.pending() == [] and len(spool.dead_letters()) == episodes
        for eid in spool.dead_letters():
            assert "max_batches_per_episode" in (spool.directory / "dead" / f"{eid}.reason").read_text()
            assert (spool.directory / "dead" / f"{eid}.ep").stat().st_size > 0
        log = c.log("a0")
        assert len(re.findall(r"storage rejected episode [0-9a-f]{32}", log)) == episodes  # logged once each
        assert "2 rejected (dead letters)" in log
        status = wait_for(c.storage_status, 10, "storage's status")
        assert status["episodes_rejected"] == episodes, status  # no resend after the rejection
        assert c.rows() == []
    finally:
        c.stop_all()
