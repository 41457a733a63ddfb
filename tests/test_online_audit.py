"""The value audit (learner.online.audit): the returns it compares against, by hand, and a real audited run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from learner.online.audit import returns, value_audit
from learner.online.cage import cage_task
from learner.online.config import method_config
from learner.online.loop import OnlineLoop

TINY = dict(hidden_dims=(16, 16), random_interactions=100, pretrain_updates=5, batch_size=16, replay_capacity=20_000)


def test_returns_by_hand():
    gamma, alpha = 0.5, 2.0
    rewards = np.array([0.0, 0.0, 8.0], np.float32)
    entropy = np.array([1.0, 3.0, -1.0], np.float32)  # -log pi of each step's action
    bonuses = np.array([0.0, 4.0, 4.0], np.float32)
    g, soft, relabelled = returns(rewards, entropy, alpha, gamma, bonuses)
    np.testing.assert_allclose(g, [2.0, 4.0, 8.0])
    # step 0: + gamma alpha H_1 + gamma^2 alpha H_2 = 0.5*6 + 0.25*(-2) = 2.5; step 1: 0.5*(-2) = -1; the last: 0
    np.testing.assert_allclose(soft, [4.5, 3.0, 8.0])
    # bonuses' return-to-go: [0 + 0.5*4 + 0.25*4, 4 + 0.5*4, 4] = [3, 6, 4]
    np.testing.assert_allclose(relabelled, [7.5, 9.0, 12.0])
    g2, soft2, _ = returns(rewards, None, alpha, gamma, np.zeros(3, np.float32))  # DDPG: no entropy
    np.testing.assert_allclose(soft2, g2)


def test_audit_runs_past_the_time_limit_and_compares_the_critic_with_the_returns(one_torch_thread):
    loop = OnlineLoop(method_config("sac-stir2", num_initial_demos=3, **TINY), cage_task("reach"))
    loop.run(total_updates=40)
    audit = value_audit(loop, episodes=2, horizon=600)
    assert audit["episodes"] == 2 and audit["horizon"] == 600
    # an untrained policy rarely reaches: its episodes run past reach's 100-step limit
    assert audit["steps"] > 2 * loop.task.make_env().unwrapped.max_steps or audit["success_rate"] > 0
    assert all(1 <= f["steps"] <= 600 for f in audit["first_steps"])
    # a terminated episode is compared whole, one cut short only where gamma^(T - t) < 1% (0.99^459 < 0.01)
    assert audit["compared_steps"] == sum(f["steps"] if f["terminated"] else max(0, f["steps"] - 459)
                                          for f in audit["first_steps"])
    assert audit["alpha"] > 0 and audit["q"] is not None
    assert audit["over_estimation"] == pytest.approx(audit["q"] - audit["relabelled_return"], abs=1e-6)
    assert audit["over_estimation_env"] == pytest.approx(audit["q"] - audit["return"], abs=1e-6)
    assert loop.env.unwrapped.max_steps == 100  # the training env is not the audit's


def test_an_audited_run_is_the_same_run(tmp_path, one_torch_thread):
    def run(audit: int) -> dict:
        out = tmp_path / f"a{audit}"
        subprocess.run([sys.executable, "-m", "learner.experiments.online", "run", "--task", "reach", "--method", "sac-demo",
                        "--updates", "40", "--hidden", "16,16", "--pretrain-updates", "5", "--out", str(out),
                        "--set", "random_interactions=100", "--set", "num_initial_demos=3",
                        "--audit-episodes", str(audit), "--audit-horizon", "150"], check=True, capture_output=True)
        return json.loads(next(out.glob("*.json")).read_text())

    plain, audited = run(0), run(2)
    assert "value_audit" not in plain and audited["value_audit"]["episodes"] == 2
    assert not audited["partial"]
    assert [h["success_rate"] for h in plain["summary"]["history"]] == [h["success_rate"] for h in audited["summary"]["history"]]
    assert [h.get("q_episode") for h in plain["summary"]["history"]] == [h.get("q_episode") for h in audited["summary"]["history"]]
