"""Tasks of the cage: success predicates, progress measures and rewards.

Everything here is a pure function of a `CageState`, a plain snapshot of the scene taken by the
environment after each control step (or built by hand in tests). Units: metres, seconds.

Reward conventions:
- lift_green, stack_green_on_red, lift_cloth: 1.0 on every step where success holds, else 0;
  episodes end by time limit (truncation) after `max_steps`.
- reach: +100 on the step that reaches the target, 0 otherwise; success is a true terminal.
- push_button: +100 on the step the button is pressed down far enough, 0 otherwise; a true terminal.
- slide: +100 on the step the block's centre enters the target square, 0 otherwise; a true terminal.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

LIFT_HEIGHT_M = 0.08
"""lift_green: the object's centre must rise this far above its resting height."""
CLOTH_LIFT_M = 0.05
"""lift_cloth: the cloth centroid must rise this far above its resting height."""
REACH_RADIUS_M = 0.03
STACK_HEIGHT_TOL_M = 0.02
STACK_SPEED_MAX_M_S = 0.05
REACH_REWARD = 100.0
BUTTON_PRESS_M = 0.006
"""push_button: the cap must be pressed this far down (of its 1 cm travel)."""
BUTTON_REWARD = 100.0
SLIDE_TARGET_HALF_M = 0.03
"""slide: half side of the target square (6 x 6 cm, axis-aligned) the block's centre must enter."""
SLIDE_SCALE_M = 0.25
"""slide: block-to-target distance at which the sliding part of progress falls to 0."""
SLIDE_REWARD = 100.0


@dataclasses.dataclass(frozen=True)
class ObjectState:
    pos: np.ndarray
    """(3,) body origin, world frame."""
    quat: np.ndarray
    """(4,) w, x, y, z."""
    linvel: np.ndarray
    """(3,) m/s, world frame."""
    rest_z: float
    """Height of the origin above the floor when resting as spawned."""
    half_extents: tuple[float, float, float]
    """Body-frame bounding-box half sizes."""
    touching_gripper: bool = False
    """Any finger or palm geom is in contact with the object."""


@dataclasses.dataclass(frozen=True)
class ClothState:
    points: np.ndarray
    """(5, 3) the four corners then the centroid, world frame."""
    centroid_vel: np.ndarray
    rest_z: float
    touching_gripper: bool = False

    @property
    def centroid(self) -> np.ndarray:
        return self.points[4]


@dataclasses.dataclass(frozen=True)
class CageState:
    """What the task functions may look at."""

    pinch_pos: np.ndarray
    finger_width_m: float
    gripper_closed: bool
    objects: dict[str, ObjectState]
    cloth: ClothState | None = None
    target: np.ndarray | None = None
    button_press_m: float | None = None
    """push_button: how far the cap is pressed down (m, 0 at rest)."""


def _clip01(x: float) -> float:
    return float(min(1.0, max(0.0, x)))


def _approach(state: CageState, point: np.ndarray, scale_m: float = 0.25) -> float:
    """1 at the point, falling linearly to 0 at `scale_m` from the pinch point."""
    return _clip01(1.0 - float(np.linalg.norm(state.pinch_pos - point)) / scale_m)


def vertical_half_extent(quat: np.ndarray, half_extents) -> float:
    """Half height (m) of the object's rotated bounding box along world z."""
    w, x, y, z = (float(v) for v in quat)
    # third row of the rotation matrix of (w, x, y, z)
    row = (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    return float(sum(abs(r) * h for r, h in zip(row, half_extents)))


def _lift_height(obj: ObjectState) -> float:
    return float(obj.pos[2] - obj.rest_z)


# --- lift_green -------------------------------------------------------------------------------


def lift_green_success(state: CageState) -> bool:
    return _lift_height(state.objects["green"]) >= LIFT_HEIGHT_M


def _pick_and_lift_progress(state: CageState, where: np.ndarray, touching: bool, lift: float, success: bool) -> float:
    """Approach (0.25), grasp (0.15) and lift (0.6) of one thing; at least 0.95 on success."""
    grasp = 1.0 if (touching and state.gripper_closed) else 0.0
    value = 0.25 * _approach(state, where) + 0.15 * max(grasp, lift) + 0.6 * lift
    return max(value, 0.95) if success else value


def lift_green_progress(state: CageState) -> float:
    green = state.objects["green"]
    lift = _clip01(_lift_height(green) / LIFT_HEIGHT_M)
    return _pick_and_lift_progress(state, green.pos, green.touching_gripper, lift, lift_green_success(state))


# --- stack_green_on_red -----------------------------------------------------------------------


def _stack_xy_tolerance(red: ObjectState) -> float:
    return max(0.015, 0.7 * min(red.half_extents[0], red.half_extents[1]))


def _stack_target_z(state: CageState) -> float:
    """Height of green's origin when resting, as it is oriented now, on red's top (red either way up)."""
    red, green = state.objects["red"], state.objects["green"]
    red_top = float(red.pos[2]) + vertical_half_extent(red.quat, red.half_extents)
    return red_top + vertical_half_extent(green.quat, green.half_extents)


def stack_green_on_red_success(state: CageState) -> bool:
    red, green = state.objects["red"], state.objects["green"]
    xy_error = float(np.linalg.norm(green.pos[:2] - red.pos[:2]))
    red_on_floor = float(red.pos[2]) - vertical_half_extent(red.quat, red.half_extents) < 0.01
    return (
        xy_error <= _stack_xy_tolerance(red)
        and abs(float(green.pos[2]) - _stack_target_z(state)) <= STACK_HEIGHT_TOL_M
        and red_on_floor
        and not green.touching_gripper
        and float(np.linalg.norm(green.linvel)) <= STACK_SPEED_MAX_M_S
    )


def stack_green_on_red_progress(state: CageState) -> float:
    red, green = state.objects["red"], state.objects["green"]
    reach = _approach(state, green.pos)
    # green's height relative to where it would sit on red, counted up to that height
    lift = _clip01(_lift_height(green) / max(1e-3, _stack_target_z(state) - green.rest_z))
    xy = _clip01(1.0 - float(np.linalg.norm(green.pos[:2] - red.pos[:2])) / 0.25)
    above = lift * xy  # only height over red counts towards placement
    released = 1.0 if (not green.touching_gripper and above > 0.9) else 0.0
    value = 0.15 * reach + 0.2 * lift + 0.45 * above + 0.2 * released
    return max(value, 0.95) if stack_green_on_red_success(state) else value


# --- lift_cloth -------------------------------------------------------------------------------


def _cloth_lift(state: CageState) -> float:
    assert state.cloth is not None, "lift_cloth needs a cloth in the state"
    return float(state.cloth.centroid[2] - state.cloth.rest_z)


def lift_cloth_success(state: CageState) -> bool:
    return _cloth_lift(state) >= CLOTH_LIFT_M


def lift_cloth_progress(state: CageState) -> float:
    cloth = state.cloth
    assert cloth is not None
    lift = _clip01(_cloth_lift(state) / CLOTH_LIFT_M)
    return _pick_and_lift_progress(state, cloth.centroid, cloth.touching_gripper, lift, lift_cloth_success(state))


# --- reach ------------------------------------------------------------------------------------


def reach_distance(state: CageState) -> float:
    assert state.target is not None, "reach needs a target in the state"
    return float(np.linalg.norm(state.pinch_pos - state.target))


def reach_success(state: CageState) -> bool:
    return reach_distance(state) <= REACH_RADIUS_M


def reach_progress(state: CageState) -> float:
    # 0.9 exactly at the success radius, 1 on the target
    return _clip01(1.0 - 0.1 * reach_distance(state) / REACH_RADIUS_M) if reach_success(state) else _clip01(
        0.9 * (1.0 - (reach_distance(state) - REACH_RADIUS_M) / 0.3)
    )


# --- push_button ------------------------------------------------------------------------------


def push_button_success(state: CageState) -> bool:
    assert state.button_press_m is not None, "push_button needs the button's press depth in the state"
    return state.button_press_m >= BUTTON_PRESS_M


def push_button_progress(state: CageState) -> float:
    """Approach of the pinch point to the cap's top (0.5) plus the press depth (0.5); >= 0.95 on success."""
    assert state.target is not None and state.button_press_m is not None
    press = _clip01(state.button_press_m / BUTTON_PRESS_M)
    value = 0.5 * _approach(state, state.target) + 0.5 * press
    return max(value, 0.95) if push_button_success(state) else min(value, 0.94)


# --- slide ------------------------------------------------------------------------------------
# After the thesis's slide-block-to-target (RLBench): push the red block across the basket floor into a
# target square. The block must stay on the floor: carried there does not count.


def _slide_block(state: CageState) -> ObjectState:
    assert state.target is not None and "red" in state.objects, "slide needs the red block and a target"
    return state.objects["red"]


def slide_distance(state: CageState) -> float:
    """Horizontal distance (m) of the block's centre from the target square's centre."""
    return float(np.linalg.norm(_slide_block(state).pos[:2] - state.target[:2]))


def slide_success(state: CageState) -> bool:
    block = _slide_block(state)
    inside = float(np.max(np.abs(block.pos[:2] - state.target[:2]))) <= SLIDE_TARGET_HALF_M
    on_floor = float(block.pos[2]) - vertical_half_extent(block.quat, block.half_extents) < 0.01
    return inside and on_floor


def slide_progress(state: CageState) -> float:
    """Approach of the pinch point to the block (0.3) plus the block's closeness to the target (0.7);
    >= 0.95 on success, below it otherwise."""
    block = _slide_block(state)
    value = 0.3 * _approach(state, block.pos) + 0.7 * _clip01(1.0 - slide_distance(state) / SLIDE_SCALE_M)
    return max(value, 0.95) if slide_success(state) else min(value, 0.94)


# --- registry ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    max_steps: int
    success: Callable[[CageState], bool]
    progress: Callable[[CageState], float]
    success_reward: float = 1.0
    """Reward on a step where success holds (dense tasks) or is reached (terminal tasks)."""
    terminal_on_success: bool = False
    """True: success ends the episode as a true terminal (discount 0)."""

    def reward(self, state: CageState) -> float:
        return self.success_reward if self.success(state) else 0.0


TASKS: dict[str, Task] = {
    "lift_green": Task("lift_green", 200, lift_green_success, lift_green_progress),
    "stack_green_on_red": Task(
        "stack_green_on_red", 200, stack_green_on_red_success, stack_green_on_red_progress
    ),
    "lift_cloth": Task("lift_cloth", 200, lift_cloth_success, lift_cloth_progress),
    "reach": Task("reach", 100, reach_success, reach_progress, REACH_REWARD, terminal_on_success=True),
    "push_button": Task("push_button", 100, push_button_success, push_button_progress, BUTTON_REWARD,
                        terminal_on_success=True),
    "slide": Task("slide", 100, slide_success, slide_progress, SLIDE_REWARD, terminal_on_success=True),
}
