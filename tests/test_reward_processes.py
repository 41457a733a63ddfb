"""The reward service as a process: trains from sketches, annotates old and new episodes exactly once,
and picks up where it left off after a SIGKILL."""

from __future__ import annotations

import json

import pytest

from tests.cluster import Cluster, wait_for
from tests.test_nes_processes import wait_exit, wait_ready

pytestmark = pytest.mark.slow

ANNOTATIONS = "SELECT episode_id, version, length(step_values) FROM reward_annotations WHERE task = 'lift_green'"


def test_reward_service_annotates_every_episode_once_across_a_sigkill(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        for name, policy, n in (("a0", "expert", 6), ("a1", "random_watcher", 4)):
            assert wait_exit(c.actor(name, n, task="lift_green", policy=policy), 180, c, name) == 0
        sketched = c.run_cli("oracle-sketch", "--task", "lift_green", "--annotators", "2")
        assert sketched.returncode == 0, sketched.stderr
        assert "20 sketches stored" in sketched.stdout
        assert c.rows("SELECT count(*) FROM reward_sketches")[0][0] == 20

        reward = c.reward("--min-sketches", "10", "--train-steps", "150", "--annotate-batch", "2", "--mu-s", "0.05",
                          "--mu-r", "0.02", env={"FLYWHEEL_REWARD_KILL_AFTER": "3"})  # dies mid-way, after its 3rd annotation
        assert wait_exit(reward, 120, c, "reward") == -9
        assert len(c.rows(ANNOTATIONS)) == 3
        c.reward("--min-sketches", "10", "--train-steps", "150", "--annotate-batch", "1")
        wait_for(lambda: len(c.rows(ANNOTATIONS)) == 10, 120, "every stored episode annotated")
        # new episodes, as they land, get annotated too
        assert wait_exit(c.actor("a2", 2, task="lift_green", policy="expert", seed=77), 120, c, "a2") == 0
        wait_for(lambda: len(c.rows(ANNOTATIONS)) == 12, 120, "the new episodes annotated")
        rows = c.rows(ANNOTATIONS)
        ids = [r[0] for r in rows]
        assert len(set(ids)) == len(ids) == 12, "an episode was annotated twice"
        assert {r[1] for r in rows} == {1}
        steps = dict(c.rows("SELECT episode_id, num_steps FROM episodes"))
        assert all(r[2] == 4 * steps[r[0]] for r in rows)  # one float32 per time step
        assert c.rows("SELECT version, num_sketches FROM reward_models WHERE task = 'lift_green'") == [(1, 20)]
        (metrics,) = c.rows("SELECT metrics_json FROM reward_models")[0]  # trained with the margins it was given
        assert {k: json.loads(metrics)[k] for k in ("mu_s", "mu_r", "train_steps")} == {"mu_s": 0.05, "mu_r": 0.02,
                                                                                       "train_steps": 150}
        assert (tmp_path / "reward_models" / "lift_green" / "v1" / "weights.safetensors").exists()
    finally:
        c.stop_all()
