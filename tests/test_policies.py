"""Policies: experts succeed on fixed conditions, random_watcher stays in the workspace, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from actors.cage import CageEnv
from actors.cage.configs import WORKSPACE_HIGH, WORKSPACE_LOW
from actors.cage.env import unpack_proprio
from actors.episodes import run_episodes
from actors.policies import POLICY_NAMES, Policy, make_policy


@pytest.mark.parametrize(
    "task, indices, needed",
    [("lift_green", (0, 1, 2), 2), ("stack_green_on_red", (0, 1, 2), 2), ("reach", (0, 1, 2, 3), 3), ("lift_cloth", (0,), 1)],
)
def test_expert_succeeds_on_fixed_conditions(task, indices, needed):
    # episode i runs evaluation condition i of the normal set with seed i
    summaries = run_episodes(task, "expert", len(indices), condition="normal", cameras=())
    assert sum(s.success for s in summaries) >= needed


def test_random_watcher_stays_in_workspace():
    env = CageEnv("lift_green", cameras=())
    policy = make_policy("random_watcher", "lift_green", seed=0)
    policy.reset(4)
    obs, _ = env.reset(seed=4)
    slack = 0.01  # the weld lets the pinch point trail its clipped target a little
    closes = 0
    for _ in range(120):
        action = policy.act(obs)
        assert action.dtype == np.float32 and action.shape == (7,) and np.all(np.abs(action) <= 1)
        closes += action[6] > 0
        obs, *_ = env.step(action)
        pos = unpack_proprio(obs["proprio"])["pinch_pos"]
        assert np.all(pos >= np.array(WORKSPACE_LOW) - slack) and np.all(pos <= np.array(WORKSPACE_HIGH) + slack)
    assert 0 < closes < 120


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_policies_deterministic_under_seed(name):
    env = CageEnv("lift_green", cameras=())

    def actions(policy: Policy) -> np.ndarray:
        policy.reset(11)
        obs, _ = env.reset(seed=11)
        out = []
        for _ in range(30):
            out.append(policy.act(obs))
            obs, *_ = env.step(out[-1])
        return np.array(out)

    first, second = make_policy(name, "lift_green"), make_policy(name, "lift_green", seed=5)
    assert isinstance(first, Policy)
    np.testing.assert_array_equal(actions(first), actions(second))


def test_make_policy_rejects_unknown():
    with pytest.raises(ValueError):
        make_policy("teleop", "lift_green")
