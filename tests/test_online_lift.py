"""lift_green as a sparse online task (issue 6, item 4): +100 on the first lifted step, a true terminal."""

from __future__ import annotations

import numpy as np

from actors.cage import CageEnv
from actors.cage.env import PRIVILEGED_LAYOUT
from actors.policies.experts import EXPERTS
from learner.online.cage import SPARSE_LIFT_REWARD, SparseSuccess, cage_task, lift_features


def rewards_until_end(env, seed: int):
    expert = EXPERTS["lift_green"](seed=seed)
    obs, info = env.reset(seed=seed)
    expert.reset(seed)
    rewards, successes = [], []
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        rewards.append(reward)
        successes.append(info["success"])
        if terminated or truncated:
            return rewards, successes, terminated, info


def test_sparse_lift_pays_once_at_the_first_lifted_step_and_ends_there():
    seed = 1  # an episode the expert lifts (seeds 2 and 3 it does not)
    dense, dense_success, dense_terminal, _ = rewards_until_end(CageEnv("lift_green", cameras=()), seed)
    assert any(dense_success) and not dense_terminal  # the expert lifts; dense lift_green only truncates
    first = dense_success.index(True)
    sparse, _, terminated, info = rewards_until_end(SparseSuccess(CageEnv("lift_green", cameras=())), seed)
    assert terminated and info["episode_success"]
    assert len(sparse) == first + 1  # the same physics up to the first lifted step, then the end
    assert sparse[-1] == SPARSE_LIFT_REWARD and not any(sparse[:-1])
    assert dense[first] == 1.0


def test_lift_task_features_hold_the_green_object():
    task = cage_task("lift_green")
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    feats = task.features(obs)
    assert feats.shape == (28,) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats[18:21], obs["privileged"][PRIVILEGED_LAYOUT["green_pos"]])
    assert lift_features.dim == 28
    env.close()
