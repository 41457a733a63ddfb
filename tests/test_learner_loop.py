"""The loop's deploy phase as processes (learner/iterate.sh): a learner that has finished its updates
keeps serving its last weights (`--linger`), an actor that joins afterwards runs them with exploration
noise, and the oracle sketches only the agent's episodes (`--episode-type agent`)."""

from __future__ import annotations

import re

import pytest

from tests.cluster import Cluster, wait_for
from tests.test_nes_processes import wait_exit, wait_ready

pytestmark = pytest.mark.slow


def test_a_lingering_learner_serves_late_actors_and_the_oracle_sketches_their_episodes(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        assert wait_exit(c.actor("d0", 3, policy="expert"), 120, c, "d0") == 0
        learner = c.learner("--steps", "10", "--publish-every", "5", "--batch-size", "8", "--sequence-length", "8",
                            "--linger")
        wait_for(lambda: "serving v10 until stopped" in c.log("learner"), 120, "the learner done and lingering")
        assert learner.poll() is None  # still up, without training further
        agents = [c.actor(f"n{i}", 2, "--exploration-noise", "0.3", policy="agent:reach", seed=50 + 10 * i)
                  for i in range(2)]
        for i, proc in enumerate(agents):
            assert wait_exit(proc, 120, c, f"n{i}") == 0  # joined after the last broadcast: fetched it
        rows = c.rows("SELECT policy_version, count(*) FROM episodes WHERE episode_type = 'agent' GROUP BY 1")
        assert rows == [(10, 4)]

        sketched = c.run_cli("oracle-sketch", "--task", "reach", "--annotators", "2", "--episode-type", "agent")
        assert sketched.returncode == 0, sketched.stderr
        assert "8 sketches stored" in sketched.stdout
        types = c.rows("SELECT DISTINCT e.episode_type FROM reward_sketches s JOIN episodes e USING (episode_id)")
        assert types == [("agent",)]
        assert learner.poll() is None
        assert re.search(r"learner: run \w+ at step 0", c.log("learner"))
        assert c.rows("SELECT max(version) FROM policies WHERE name = 'reach'") == [(10,)]
    finally:
        c.stop_all()


def test_exploration_noise_is_refused_for_other_policies(tmp_path):
    c = Cluster(tmp_path)
    for policy, noise in (("expert", "0.3"), ("agent:reach", "1.5"), ("online:reach", "0.2")):
        proc = c.actor("x", 1, "--exploration-noise", noise, policy=policy)
        assert proc.wait(timeout=60) == 2
        assert "bad settings" in c.log("x") and "exploration" in c.log("x")
