"""The value audit (learner.online.audit): the returns it compares against, by hand, and a real audited run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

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


def test_audit_runs_past_the_time_limit_and_leaves_the_run_as_it_was(one_torch_thread):
    loop = OnlineLoop(method_config("sac-stir2", num_initial_demos=3, **TINY), cage_task("reach"))
    loop.run(total_updates=40)
    before = (torch.get_rng_state(), loop.rng.bit_generator.state, len(loop.agent_buffer), loop.summary.env_steps,
              {k: v.clone() for k, v in loop.learner.critics.state_dict().items()}, loop.env.unwrapped.max_steps)
    audit = value_audit(loop, episodes=2, horizon=500)
    assert audit["episodes"] == 2 and audit["horizon"] == 500 and audit["alpha"] > 0
    # an untrained policy rarely reaches: an episode runs on past reach's 100-step limit, to the horizon
    cut = [f for f in audit["first_steps"] if not f["terminated"]]
    assert any(f["steps"] == 500 for f in cut), audit["first_steps"]
    assert all(f["steps"] <= 500 for f in audit["first_steps"])
    # of a cut episode only the steps with gamma^(T - t) < 1% count: 0.99^459 < 0.01 <= 0.99^458
    assert audit["compared_steps"] == sum(f["steps"] if f["terminated"] else max(0, f["steps"] - 459)
                                          for f in audit["first_steps"])
    assert 0.99 ** 459 < 0.01 <= 0.99 ** 458
    # the first step's Q is the critic's on that state and action: an untrained critic is nowhere near 0 return
    assert all(np.isfinite(f["q"]) and f["return"] == 0.0 for f in cut)
    after = (torch.get_rng_state(), loop.rng.bit_generator.state, len(loop.agent_buffer), loop.summary.env_steps,
             loop.learner.critics.state_dict(), loop.env.unwrapped.max_steps)
    assert torch.equal(before[0], after[0]) and before[1] == after[1] and before[2:4] == after[2:4]
    assert all(torch.equal(before[4][k], after[4][k]) for k in before[4])
    assert before[5] == after[5] == 100  # the training env keeps its limit; the audit's own env is raised
    assert value_audit(loop, episodes=2, horizon=500)["first_steps"] == audit["first_steps"]  # seeded: the same again


def test_a_horizon_that_compares_nothing_is_refused(tmp_path):
    loop = OnlineLoop(method_config("sac-demo", num_initial_demos=0, **TINY), cage_task("reach"))
    with pytest.raises(ValueError, match="must exceed 459"):
        value_audit(loop, episodes=1, horizon=300)
    run = subprocess.run([sys.executable, "-m", "learner.experiments.online", "run", "--updates", "10", "--out", str(tmp_path),
                          "--audit-episodes", "2", "--audit-horizon", "200"], capture_output=True, text=True)
    assert run.returncode != 0 and "must exceed 459" in run.stderr and not list(tmp_path.glob("*.json"))


def test_an_audited_run_writes_its_audit_and_the_same_curve(tmp_path, one_torch_thread):
    def run(audit: int) -> dict:
        out = tmp_path / f"a{audit}"
        subprocess.run([sys.executable, "-m", "learner.experiments.online", "run", "--task", "reach", "--method", "sac-demo",
                        "--updates", "160", "--hidden", "16,16", "--pretrain-updates", "5", "--out", str(out),
                        "--set", "random_interactions=100", "--set", "num_initial_demos=3",
                        "--audit-episodes", str(audit), "--audit-horizon", "460"], check=True, capture_output=True)
        return json.loads(next(out.glob("*.json")).read_text())

    plain, audited = run(0), run(2)
    assert "value_audit" not in plain and audited["value_audit"]["episodes"] == 2 and not audited["partial"]
    assert audited["compute"]["cpu"]  # the machine is named: another CPU parts a seed's run
    curve = lambda doc: [{k: v for k, v in h.items() if k != "wall_s"} for h in doc["summary"]["history"]]  # noqa: E731
    assert curve(plain) == curve(audited) and len(curve(plain)) > 1
