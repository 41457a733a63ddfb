"""The slide task (issue 17, item 4): push the red block across the basket floor into the target square."""

from __future__ import annotations

import math

import numpy as np
import pytest

from actors.cage import GYM_IDS, TASKS, CageEnv, eval_configs, sample_config
from actors.cage.configs import BASKET_HALF_M, SLIDE_PUSHER_CLEARANCE_M, UNSEEN_SHAPES, footprint_radius
from actors.cage.labels import OBJECTS
from actors.cage.tasks import SLIDE_REWARD, SLIDE_TARGET_HALF_M, CageState, ObjectState
from actors.episodes import run_episodes
from actors.policies import EXPERTS, make_policy


def _state(block_xy, block_z=0.02, pinch=(0.0, 0.0, 0.1), target=(0.05, 0.05, 0.0)) -> CageState:
    block = ObjectState(pos=np.array([*block_xy, block_z]), quat=np.array([1.0, 0, 0, 0]), linvel=np.zeros(3),
                        rest_z=0.02, half_extents=(0.02, 0.02, 0.02))
    return CageState(pinch_pos=np.array(pinch), finger_width_m=0.0, gripper_closed=True, objects={"red": block},
                     target=np.array(target))


def test_slide_success_and_progress_on_hand_built_states():
    task = TASKS["slide"]
    assert task.terminal_on_success and task.max_steps == 100
    inside = _state((0.05 + 0.9 * SLIDE_TARGET_HALF_M, 0.05 - 0.9 * SLIDE_TARGET_HALF_M))
    corner_out = _state((0.05 + 1.1 * SLIDE_TARGET_HALF_M, 0.05))
    lifted = _state((0.05, 0.05), block_z=0.08)  # over the square but carried, not slid
    assert task.success(inside) and task.reward(inside) == SLIDE_REWARD
    assert not task.success(corner_out) and task.reward(corner_out) == 0.0
    assert not task.success(lifted)
    assert task.progress(inside) >= 0.95 and task.progress(corner_out) <= 0.94 and task.progress(lifted) <= 0.94
    far, nearer = _state((-0.15, -0.1)), _state((-0.05, 0.0))
    assert task.progress(far) < task.progress(nearer) < task.progress(corner_out)


@pytest.mark.parametrize("condition", ["train", "normal", "hard", "unseen"])
def test_slide_configs_leave_room_to_push(condition):
    near, far = (0.15, 0.22) if condition == "hard" else (0.10, 0.18)
    for seed in range(40):
        config = sample_config("slide", seed, condition)
        (block,) = config.objects
        assert block.name == "red" and config.target[2] == 0.0
        assert (block.shape in UNSEEN_SHAPES) == (condition == "unseen")
        target = np.array(config.target[:2])
        assert np.all(np.abs(target) <= BASKET_HALF_M - SLIDE_TARGET_HALF_M)
        offset = target - (block.x, block.y)
        assert near - 1e-4 <= np.linalg.norm(offset) <= far + 1e-4
        pusher = np.array([block.x, block.y]) - (footprint_radius(block) + SLIDE_PUSHER_CLEARANCE_M) * offset / np.linalg.norm(offset)
        assert np.all(np.abs(pusher) <= BASKET_HALF_M)


def test_slide_is_listed_wherever_tasks_are():
    from deploy.cli import build_parser

    assert GYM_IDS["slide"] == "flywheel/Slide-v0" and "slide" in EXPERTS
    parser = build_parser()
    for command in (["run-episodes"], ["actor"], ["eval", "--policy", "expert"]):
        assert parser.parse_args([*command, "--task", "slide"]).task == "slide"


def test_slide_target_square_is_seen_but_never_touched():
    env = CageEnv("slide", cameras=("front_left",), labels=True)
    try:
        config = eval_configs("slide", "normal")[1]
        obs, _ = env.reset(options={"config": config})
        geom = env.model.geom("target")
        assert geom.contype[0] == 0 and geom.conaffinity[0] == 0
        cid = env.model.camera("front_left").id
        pos, rot = env.data.cam_xpos[cid], env.data.cam_xmat[cid].reshape(3, 3)
        x, y, z = rot.T @ (np.array(config.target) + [0, 0, 0.001] - pos)
        focal = 40 / math.tan(math.radians(float(env.model.cam_fovy[cid])) / 2)
        assert obs["front_left_segmentation"][int(40 - focal * y / -z), int(64 + focal * x / -z)] == OBJECTS
    finally:
        env.close()


def test_slide_expert_succeeds_on_most_train_conditions():
    summaries = run_episodes("slide", "expert", 20, condition="train", cameras=())
    assert sum(s.success for s in summaries) >= 16  # measured 19 / 20 (docs/CAGE.md)
    assert all(s.end_reason != "safety" for s in summaries)


@pytest.mark.parametrize("condition, needed", [("normal", 8), ("hard", 7), ("unseen", 7)])
def test_slide_expert_on_the_evaluation_sets(condition, needed):
    summaries = run_episodes("slide", "expert", 10, condition=condition, cameras=())
    assert sum(s.success for s in summaries) >= needed


def test_slide_expert_is_deterministic_under_seed():
    env = CageEnv("slide", cameras=())
    try:
        def actions(seed: int) -> np.ndarray:
            policy = make_policy("expert", "slide", seed)
            policy.reset(7)
            obs, _ = env.reset(seed=7)
            out = []
            for _ in range(25):
                out.append(policy.act(obs))
                obs, *_ = env.step(out[-1])
            return np.array(out)

        np.testing.assert_array_equal(actions(0), actions(5))
    finally:
        env.close()
