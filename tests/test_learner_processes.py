"""Storage, the learner and two agent actors as processes: policy versions rise on the actors, and a
learner killed mid-run and restarted continues the lineage."""

from __future__ import annotations

import re

import pytest

from tests.cluster import Cluster, wait_for
from tests.test_nes_processes import wait_exit, wait_ready

pytestmark = pytest.mark.slow

AGENT_VERSIONS = ("SELECT actor_id, policy_version FROM episodes WHERE episode_type = 'agent' "
                  "ORDER BY start_time_ns")


def test_versions_rise_and_survive_a_learner_sigkill(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        for name, policy, n in (("d0", "expert", 4), ("d1", "random_watcher", 2)):
            assert wait_exit(c.actor(name, n, policy=policy), 120, c, name) == 0
        knobs = ("--publish-every", "5", "--batch-size", "8", "--sequence-length", "8")
        learner = c.learner(*knobs)
        for name in ("b0", "b1"):
            c.actor(name, "forever", policy="agent:reach")

        def versions():
            return [v for _, v in c.rows(AGENT_VERSIONS)]

        wait_for(lambda: len({v for v in versions() if v > 0}) >= 2, 180, "agent episodes under two learned versions")
        c.kill(learner)
        run_id = re.search(r"learner: run (\w+) at step 0", c.log("learner")).group(1)
        c.learner(*knobs)
        resumed = wait_for(lambda: re.findall(rf"learner: run {run_id} at step (\d+)", c.log("learner"))[1:], 60,
                           "the restarted learner to resume the same run")
        step = int(resumed[0])
        assert step > 0 and step % 5 == 0  # its last checkpoint, which is also the last version it broadcast
        # versions up to `step` may still come from the killed learner; a newer one only from the resumed run
        wait_for(lambda: max(versions()) > step, 180, "a version from the resumed learner")
        rows = c.rows(AGENT_VERSIONS)
        for actor in ("b0", "b1"):
            mine = [v for a, v in rows if a == actor]
            assert mine == sorted(mine), f"{actor} went back to an older version: {mine}"
            assert mine[-1] > 0
        policies = [v for (v,) in c.rows("SELECT version FROM policies WHERE name = 'reach' ORDER BY version")]
        assert policies and all(v % 5 == 0 for v in policies) and step in policies  # every broadcast, by SQL
    finally:
        c.stop_all()
