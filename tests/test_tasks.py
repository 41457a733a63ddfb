"""Task predicates, progress and rewards on hand-built states."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from actors.cage import CageEnv, sample_config
from actors.cage.tasks import (
    LIFT_HEIGHT_M,
    REACH_REWARD,
    TASKS,
    CageState,
    ClothState,
    ObjectState,
    lift_cloth_progress,
    lift_cloth_success,
    lift_green_progress,
    lift_green_success,
    reach_progress,
    reach_success,
    stack_green_on_red_progress,
    stack_green_on_red_success,
)


def _obj(x, y, z, rest_z=0.02, half=(0.02, 0.02, 0.02), vel=(0, 0, 0), touching=False) -> ObjectState:
    return ObjectState(np.array([x, y, z]), np.array([1.0, 0, 0, 0]), np.array(vel, float), rest_z, half, touching)


def _state(green, red=None, pinch=(0.0, 0.0, 0.13), closed=False, target=None, cloth=None) -> CageState:
    objects = {"red": red or _obj(0.1, 0.1, 0.02), "blue": _obj(-0.1, -0.1, 0.02)}
    if green is not None:
        objects["green"] = green
    return CageState(np.array(pinch), 0.05, closed, objects, cloth, None if target is None else np.array(target))


# --- pure functions on hand-built states ------------------------------------------------------


def test_lift_green_threshold_and_progress():
    resting = _state(_obj(0, 0, 0.02), pinch=(0.2, 0.2, 0.15))
    held_low = _state(_obj(0, 0, 0.05, touching=True), pinch=(0, 0, 0.05), closed=True)
    lifted = _state(_obj(0, 0, 0.02 + LIFT_HEIGHT_M + 0.001, touching=True), pinch=(0, 0, 0.1), closed=True)
    assert not lift_green_success(resting) and not lift_green_success(held_low)
    assert lift_green_success(lifted)
    values = [lift_green_progress(s) for s in (resting, held_low, lifted)]
    assert values == sorted(values) and values[-1] >= 0.9 and values[0] < 0.3


def test_stack_predicate():
    red = _obj(0.05, 0.05, 0.02, half=(0.03, 0.03, 0.02))
    on_top = _obj(0.055, 0.045, 0.02 + 0.02 + 0.02)  # red centre + red half height + green rest height
    assert stack_green_on_red_success(_state(on_top, red, pinch=(0.05, 0.05, 0.15)))
    assert stack_green_on_red_progress(_state(on_top, red, pinch=(0.05, 0.05, 0.15))) >= 0.9
    beside = _obj(0.12, 0.05, 0.02)
    assert not stack_green_on_red_success(_state(beside, red))
    held = dataclasses.replace(on_top, touching_gripper=True)
    assert not stack_green_on_red_success(_state(held, red, closed=True))
    falling = dataclasses.replace(on_top, linvel=np.array([0.0, 0.0, -0.3]))
    assert not stack_green_on_red_success(_state(falling, red))
    hovering = dataclasses.replace(on_top, pos=on_top.pos + [0, 0, 0.05])
    assert not stack_green_on_red_success(_state(hovering, red))
    assert stack_green_on_red_progress(_state(beside, red)) < 0.5


def test_lift_cloth_predicate():
    def cloth(z):
        corners = np.array([[-0.07, -0.07, z], [0.07, -0.07, z], [-0.07, 0.07, z], [0.07, 0.07, z]])
        return ClothState(np.vstack([corners, [[0.0, 0.0, z]]]), np.zeros(3), 0.004, touching_gripper=z > 0.01)

    flat, lifted = _state(None, cloth=cloth(0.004)), _state(None, pinch=(0, 0, 0.1), closed=True, cloth=cloth(0.07))
    assert not lift_cloth_success(flat) and lift_cloth_success(lifted)
    assert lift_cloth_progress(flat) < lift_cloth_progress(lifted) and lift_cloth_progress(lifted) >= 0.9


def test_reach_predicate_and_progress():
    at = _state(_obj(0, 0, 0.02), pinch=(0.05, 0.05, 0.1), target=(0.05, 0.06, 0.1))
    far = _state(_obj(0, 0, 0.02), pinch=(-0.1, -0.1, 0.15), target=(0.05, 0.06, 0.1))
    assert reach_success(at) and not reach_success(far)
    assert reach_progress(at) >= 0.9 > reach_progress(far)
    assert TASKS["reach"].reward(at) == REACH_REWARD and TASKS["reach"].reward(far) == 0.0
    assert TASKS["lift_green"].reward(at) == 0.0


# --- the same predicates on states set in the simulator ---------------------------------------


def _set_body(env: CageEnv, name: str, pos) -> None:
    qadr = env.model.joint(f"{name}_free").qposadr[0]
    env.data.qpos[qadr:qadr + 3] = pos
    env.data.qpos[qadr + 3:qadr + 7] = (1, 0, 0, 0)
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)


def test_lift_success_from_simulated_qpos():
    env = CageEnv("lift_green", cameras=())
    env.reset(seed=0)
    green = env.config.object("green")
    assert not TASKS["lift_green"].success(env.state())
    _set_body(env, "green", (green.x, green.y, 0.12))
    assert TASKS["lift_green"].success(env.state())


@pytest.mark.parametrize("seed", [0, 1])
def test_stack_success_from_simulated_qpos(seed):
    env = CageEnv("stack_green_on_red", cameras=())
    env.reset(seed=seed)
    red, green = env.config.object("red"), env.config.object("green")
    from actors.cage.configs import half_extents, rest_height

    # put green just above red's top, move the gripper away, let it settle
    _set_body(env, "green", (red.x, red.y, 2 * rest_height(red) + rest_height(green) + 0.003))
    away = np.zeros(7, np.float32)
    away[2] = 1.0
    for _ in range(5):
        _, reward, *_ , info = env.step(away)
    assert info["success"] and reward == 1.0, env.state().objects["green"]
    # beside red, on the floor: not stacked
    _set_body(env, "green", (red.x + half_extents(red)[0] + 0.05, red.y, rest_height(green)))
    assert not TASKS["stack_green_on_red"].success(env.state())


def test_reach_terminal_in_simulation():
    config = sample_config("reach", 0)
    config = dataclasses.replace(config, target=config.gripper_start)
    env = CageEnv("reach", cameras=())
    env.reset(options={"config": config})
    _, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert reward == REACH_REWARD and terminated and not truncated
    assert info["end_reason"] == "terminal" and info["success"] and info["episode_success"]
