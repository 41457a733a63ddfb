"""push_button: predicate and progress on hand-built states, the button's physics, the scripted expert.

(The task's gym id is also in the cage contract suite, tests/test_cage_contract.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from actors.cage import CageEnv, eval_configs, sample_config
from actors.cage.configs import BASKET_HALF_M, BUTTON_CAP_TOP_M
from actors.cage.env import unpack_privileged, unpack_proprio
from actors.cage.tasks import BUTTON_PRESS_M, BUTTON_REWARD, TASKS, CageState, push_button_progress, push_button_success
from actors.episodes import run_episodes

TOP = np.array([0.05, -0.02, BUTTON_CAP_TOP_M])


def _state(press: float, pinch=(0.0, 0.0, 0.13)) -> CageState:
    return CageState(np.array(pinch), 0.0, True, {}, None, TOP, button_press_m=press)


def test_success_needs_the_press_depth():
    assert not push_button_success(_state(0.0))
    assert not push_button_success(_state(BUTTON_PRESS_M - 1e-4))
    assert push_button_success(_state(BUTTON_PRESS_M))
    assert TASKS["push_button"].reward(_state(0.008)) == BUTTON_REWARD and TASKS["push_button"].reward(_state(0.0)) == 0.0
    assert TASKS["push_button"].terminal_on_success and TASKS["push_button"].max_steps == 100


def test_progress_rises_with_approach_then_press():
    far = push_button_progress(_state(0.0, pinch=(-0.15, 0.15, 0.16)))
    above = push_button_progress(_state(0.0, pinch=TOP + [0, 0, 0.02]))
    half = push_button_progress(_state(BUTTON_PRESS_M / 2, pinch=TOP))
    done = push_button_progress(_state(BUTTON_PRESS_M, pinch=TOP - [0, 0, 0.006]))
    assert 0.0 <= far < above < half < done and half < 0.95 <= done <= 1.0
    # an un-pressed button never looks done, even with the pinch point on the cap
    assert push_button_progress(_state(0.0, pinch=TOP)) < 0.95


def test_configs_hold_only_the_button():
    for condition in ("train", "normal", "hard", "unseen"):
        for seed in range(20):
            config = sample_config("push_button", seed, condition)
            assert config.objects == () and config.target[2] == BUTTON_CAP_TOP_M
            assert max(abs(config.target[0]), abs(config.target[1])) < BASKET_HALF_M - 0.03
    hard = [max(abs(c.target[0]), abs(c.target[1])) for c in eval_configs("push_button", "hard")]
    assert min(hard) > 0.11  # along a wall or in a corner


def test_pressing_with_closed_fingers_clicks_and_open_fingers_straddle_the_cap():
    env = CageEnv("push_button", cameras=())
    try:
        for close, expect in ((1.0, True), (-1.0, False)):
            obs, info = env.reset(seed=3)
            target = unpack_privileged(obs["privileged"])["target"]
            assert np.allclose(target, env.config.target) and not info["success"]
            done = False
            for _ in range(60):
                pos = unpack_proprio(obs["proprio"])["pinch_pos"]
                goal = target + [0, 0, 0.03 if np.linalg.norm(pos[:2] - target[:2]) > 0.005 else 0.0]
                action = np.zeros(7, np.float32)
                action[:3] = np.clip((goal - pos) / 0.015, -1, 1)
                action[6] = close
                obs, reward, terminated, truncated, info = env.step(action)
                if terminated:
                    done = True
                    assert reward == BUTTON_REWARD and info["end_reason"] == "terminal"
                    break
            assert done == expect, (close, env.state().button_press_m)
            if not expect:  # the open fingers passed either side: the cap never moved
                assert env.state().button_press_m < 1e-3
    finally:
        env.close()


@pytest.mark.parametrize("condition", ["normal", "hard"])
def test_expert_presses_the_button(condition):
    summaries = run_episodes("push_button", "expert", 6, condition=condition, cameras=())
    assert sum(s.success for s in summaries) >= 4
    assert all(s.steps < 40 for s in summaries if s.success)
