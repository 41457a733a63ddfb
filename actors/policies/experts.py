"""Scripted experts: state machines over proprio + privileged observations, P-control to waypoints.

They stand in for teleoperated demonstrations, so they are deliberately imperfect, as their `Mistakes`
say (actors.policies.mistakes): Gaussian noise on the velocity commands every step, and with
`sloppy_probability` an attempt misjudges the object's (or target's) position by a few centimetres;
the "counterfactual" profile adds the gripper's mistakes (early, late and spurious closes, drops) and
tilted rotations. A failed grasp is noticed (the fingers close on nothing), as is a drop, and retried,
up to `max_attempts` times. `settings()` is what the episode records about how it was made.
"""

from __future__ import annotations

import math

import numpy as np

from actors.cage.configs import WORKSPACE_HIGH, WORKSPACE_LOW
from actors.cage.env import ROTATION_LIMITS_RAD, quat_to_euler, unpack_privileged, unpack_proprio
from actors.cage.tasks import vertical_half_extent
from actors.policies.base import servo_action, wrap_angle
from actors.policies.mistakes import Mistakes

_Z_MIN = WORKSPACE_LOW[2]
_Z_MAX = WORKSPACE_HIGH[2]
_EMPTY_GRASP_WIDTH_M = 0.004
"""Finger gap below which the gripper has closed on nothing."""
_FINGERTIP_BELOW_PINCH_M = 0.012
"""The fingertips are this far below the pinch point."""


def grasp_yaw(object_quat: np.ndarray, half_extents: np.ndarray, current_yaw: float) -> float:
    """Gripper yaw that closes the fingers (gripper x) across the object's narrower horizontal side,
    folded into the gripper's yaw range; symmetric objects keep the yaw nearest the current one."""
    object_yaw = float(quat_to_euler(object_quat)[2])
    hx, hy = float(half_extents[0]), float(half_extents[1])
    if abs(hx - hy) < 0.003:
        candidates = [object_yaw + k * math.pi / 2 for k in range(4)]
    else:
        base = object_yaw if hx <= hy else object_yaw + math.pi / 2
        candidates = [base, base + math.pi]
    limit = ROTATION_LIMITS_RAD[2]
    folded = [wrap_angle(c) for c in candidates]
    folded = [c for c in folded if abs(c) <= limit] or [float(np.clip(folded[0], -limit, limit))]
    return min(folded, key=lambda c: abs(wrap_angle(c - current_yaw)))


class _Expert:
    """Shared machinery: per-episode rng, noise, mistakes, waypoint servoing."""

    name = "expert"
    task = ""
    sloppy = (0.3, (0.03, 0.05))
    """This task's sloppiness (probability, offset range in m) where the mistakes leave it to the task."""

    def __init__(self, seed: int = 0, mistakes: Mistakes | None = None) -> None:
        self.mistakes = (mistakes or Mistakes()).with_task_defaults(*self.sloppy)
        self._noise_scale = np.array([self.mistakes.translation_noise] * 3 + [self.mistakes.rotation_noise] * 3)
        self.reset(seed)

    @property
    def max_attempts(self) -> int:
        return self.mistakes.max_attempts

    def settings(self) -> dict:
        """What the episode records about this demonstrator (EpisodeStart.policy_config_json)."""
        return {"policy": "expert", "task": self.task, "mistakes": self.mistakes.to_json_dict()}

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._phase = "approach"
        self._phase_steps = 0
        self._attempts = 1
        self._twitch_steps = 0
        self._new_attempt_bias()

    def _new_attempt_bias(self) -> None:
        """A sloppy attempt aims off the object by a fixed horizontal offset; a tilted one not level."""
        m = self.mistakes
        self._bias = np.zeros(3)
        if self._rng.random() < m.sloppy_probability:
            angle = self._rng.uniform(0, 2 * math.pi)
            r = self._rng.uniform(*m.sloppy_offset_m)
            self._bias[:2] = r * math.cos(angle), r * math.sin(angle)
        # every draw below only where its mistake is on: the "paper" profile's episodes stay as they were
        self._tilt = tuple(self._rng.uniform(-m.tilt_rad, m.tilt_rad, 2)) if m.tilt_rad > 0 else (0.0, 0.0)

    def _goto(self, phase: str) -> None:
        self._phase, self._phase_steps = phase, 0

    def _servo(self, p: dict, target: np.ndarray, yaw: float, close: bool, gain: float = 0.8) -> np.ndarray:
        target = np.clip(target, WORKSPACE_LOW, WORKSPACE_HIGH)
        action = servo_action(p["pinch_pos"], p["pinch_euler"], target, yaw, close, gain, self._tilt)
        action[:6] += (self._rng.normal(0.0, 1.0, 6) * self._noise_scale).astype(np.float32)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _gripper_mistakes(self, action: np.ndarray) -> np.ndarray:
        """Twitches (the command flips for 1-3 steps) and a varied magnitude; open/close is the sign."""
        m = self.mistakes
        if m.spurious_toggle > 0:
            if self._twitch_steps == 0 and self._rng.random() < m.spurious_toggle:
                self._twitch_steps = int(self._rng.integers(1, 4))
            if self._twitch_steps > 0:
                self._twitch_steps -= 1
                action[6] = -action[6]
        low, high = m.gripper_magnitude
        if low < 1.0:
            action[6] = np.float32(np.sign(action[6]) * self._rng.uniform(low, high))
        return action

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        p = unpack_proprio(observation["proprio"])
        s = unpack_privileged(observation["privileged"])
        self._phase_steps += 1
        return self._gripper_mistakes(self._step(p, s))

    def _step(self, p: dict, s: dict) -> np.ndarray:
        return self._act(p, s)

    def _act(self, p: dict, s: dict) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class _PickExpert(_Expert):
    """Approach above an object, descend, close, lift; subclasses say what to do once lifted."""

    obj = "green"
    hover_m = 0.05
    lift_z = _Z_MAX
    held_phases = ("lift", "carry", "lower")
    """Phases in which the object should be in the fingers (where a drop can happen)."""

    def _new_attempt_bias(self) -> None:
        """Besides the aim: this attempt's gripper mistakes (each drawn only where it is switched on)."""
        super()._new_attempt_bias()
        m = self.mistakes
        early = m.early_close > 0 and self._rng.random() < m.early_close
        self._early_close_m = float(self._rng.uniform(0.005, 0.03)) if early else None
        low, high = m.late_close_steps
        self._late_close_steps = int(self._rng.integers(low, high + 1)) if high > 0 else 0
        drop = m.drop > 0 and self._rng.random() < m.drop
        self._drop_after = int(self._rng.integers(1, 16)) if drop else None
        self._held_steps = 0
        self._close_at: np.ndarray | None = None

    def _step(self, p: dict, s: dict) -> np.ndarray:
        """A planned drop: open for 3 steps where the object is held, then a new attempt (if one is left)."""
        pos = p["pinch_pos"].astype(np.float64)
        if self._phase == "drop":
            if self._phase_steps > 3:
                if self._attempts < self.max_attempts:
                    self._attempts += 1
                    self._new_attempt_bias()
                    self._goto("approach")
                else:
                    self._goto("dropped")
            return self._servo(p, pos, self._yaw_target, close=False)
        if self._phase == "dropped":  # no attempt left: rise with open fingers
            return self._servo(p, np.array([*pos[:2], _Z_MAX]), self._yaw_target, close=False)
        if self._drop_after is not None and self._phase in self.held_phases:
            self._held_steps += 1
            if self._held_steps >= self._drop_after:
                self._drop_after = None
                self._goto("drop")
                self._phase_steps = 1
                return self._servo(p, pos, self._yaw_target, close=False)
        return self._act(p, s)

    def _grasp_point(self, s: dict) -> np.ndarray:
        pos = s[f"{self.obj}_pos"].astype(np.float64)
        return np.array([pos[0], pos[1], max(_Z_MIN, pos[2])]) + self._bias

    def _yaw(self, p: dict, s: dict) -> float:
        return grasp_yaw(s[f"{self.obj}_quat"], s[f"{self.obj}_half_extents"], float(p["pinch_euler"][2]))

    def _pick(self, p: dict, s: dict) -> np.ndarray | None:
        """Actions until the object is held and lifted; None once the caller should take over."""
        grasp = self._grasp_point(s)
        top = float(s[f"{self.obj}_pos"][2] + s[f"{self.obj}_half_extents"][2])
        pos = p["pinch_pos"]
        if self._phase == "approach":
            self._yaw_target = self._yaw(p, s)
            hover = np.array([grasp[0], grasp[1], max(top + self.hover_m, 0.08)])
            xy_error = np.linalg.norm(pos[:2] - hover[:2])
            yaw_error = abs(wrap_angle(self._yaw_target - float(p["pinch_euler"][2])))
            if (xy_error < 0.008 and yaw_error < 0.08) or self._phase_steps > 40:
                self._goto("descend")
            return self._servo(p, hover, self._yaw_target, close=False)
        if self._phase == "descend":
            # fingertips 12 mm below the pinch point, then early_close_m of air above the object's top
            early = self._early_close_m is not None and pos[2] - top < _FINGERTIP_BELOW_PINCH_M + self._early_close_m
            if early:  # stop and close right here, in the air above it
                self._goto("close")
                self._close_at, self._phase_steps = np.array(pos, np.float64), 1
            else:
                if abs(pos[2] - grasp[2]) < 0.006 or self._phase_steps > 25:
                    self._goto("close")
                return self._servo(p, grasp, self._yaw_target, close=False)
        if self._phase == "close":  # a late close holds the fingers open for its first steps
            closing = self._phase_steps > self._late_close_steps
            if self._phase_steps > 5 + self._late_close_steps:
                self._goto("lift")
            at = grasp if self._close_at is None else self._close_at
            return self._servo(p, at, self._yaw_target, close=closing)
        if self._phase == "lift":
            if p["finger_width"][0] < _EMPTY_GRASP_WIDTH_M and self._attempts < self.max_attempts:
                self._attempts += 1
                self._new_attempt_bias()
                self._goto("approach")
                return self._servo(p, pos + [0, 0, 0.03], self._yaw_target, close=False)
            return None
        return None


class LiftExpert(_PickExpert):
    task = "lift_green"

    def _act(self, p: dict, s: dict) -> np.ndarray:
        action = self._pick(p, s)
        if action is not None:
            return action
        target = np.array([*p["pinch_pos"][:2], self.lift_z])
        return self._servo(p, target, self._yaw_target, close=True)


class StackExpert(_PickExpert):
    task = "stack_green_on_red"

    def _act(self, p: dict, s: dict) -> np.ndarray:
        if self._phase not in ("carry", "lower", "release", "retreat"):
            action = self._pick(p, s)
            if action is not None:
                return action
            self._goto("carry")
        pos = p["pinch_pos"].astype(np.float64)
        green, red = s["green_pos"].astype(np.float64), s["red_pos"].astype(np.float64)
        red_top = float(red[2]) + vertical_half_extent(s["red_quat"], s["red_half_extents"])
        green_drop = float(green[2] - (pos[2]))  # green origin relative to the pinch point
        green_half = vertical_half_extent(s["green_quat"], s["green_half_extents"])
        place_z = red_top + green_half + 0.006 - green_drop
        # move so that green (not the pinch point) ends above red
        over_red = pos[:2] + (red[:2] - green[:2])
        if self._phase == "carry":
            carry_z = min(_Z_MAX, place_z + 0.04)
            if pos[2] < carry_z - 0.01:  # first rise straight up
                return self._servo(p, np.array([*pos[:2], carry_z]), self._yaw_target, close=True)
            if np.linalg.norm(green[:2] - red[:2]) < 0.006 or self._phase_steps > 60:
                self._goto("lower")
            return self._servo(p, np.array([*over_red, carry_z]), self._yaw_target, close=True)
        if self._phase == "lower":
            if pos[2] < place_z + 0.004 or self._phase_steps > 25:
                self._goto("release")
            return self._servo(p, np.array([*over_red, place_z]), self._yaw_target, close=True, gain=0.5)
        if self._phase == "release":
            if self._phase_steps > 4:
                self._goto("retreat")
            return self._servo(p, pos, self._yaw_target, close=False)
        return self._servo(p, np.array([*pos[:2], _Z_MAX]), self._yaw_target, close=False)


class ClothExpert(LiftExpert):
    """Pinch the cloth against the floor near its centroid and lift it."""

    task = "lift_cloth"

    def _new_attempt_bias(self) -> None:
        """A sloppy cloth attempt misjudges the height and closes above the cloth."""
        super()._new_attempt_bias()
        if np.any(self._bias):
            self._bias = np.array([0.0, 0.0, self._rng.uniform(0.012, 0.025)])

    def _grasp_point(self, s: dict) -> np.ndarray:
        c = s["cloth_points"][4].astype(np.float64)
        return np.array([c[0], c[1], _Z_MIN]) + self._bias

    def _yaw(self, p: dict, s: dict) -> float:
        corners = s["cloth_points"][:2].astype(np.float64)
        edge = corners[1] - corners[0]
        cloth_yaw = math.atan2(edge[1], edge[0])
        return grasp_yaw(np.array([math.cos(cloth_yaw / 2), 0, 0, math.sin(cloth_yaw / 2)]), np.ones(3), float(p["pinch_euler"][2]))


class ReachExpert(_Expert):
    """Servo to the marker. A sloppy demonstrator misjudges the marker's position sideways of its
    line of approach, so its straight path passes outside the success radius."""

    task = "reach"
    sloppy = (0.2, (0.05, 0.08))

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._aim: np.ndarray | None = None

    def _act(self, p: dict, s: dict) -> np.ndarray:
        target = s["target"].astype(np.float64)
        if self._aim is None:
            self._aim = target
            offset = float(np.linalg.norm(self._bias))
            if offset > 0:
                approach = target - p["pinch_pos"]
                side = np.cross(approach, self._rng.normal(size=3))
                self._aim = target + offset * side / max(1e-9, float(np.linalg.norm(side)))
        return self._servo(p, self._aim, 0.0, close=False)


class PushButtonExpert(_Expert):
    """Close the fingers, hover above the button, press straight down until it clicks. A sloppy
    demonstrator misjudges the button's position sideways and presses beside the cap."""

    task = "push_button"
    sloppy = (0.2, (0.035, 0.06))
    hover_m = 0.035
    """Height of the fingertips above the cap's top while lining up."""

    def _act(self, p: dict, s: dict) -> np.ndarray:
        cap_top = s["target"].astype(np.float64) + self._bias
        tip_below_pinch = 0.012  # the fingertips are 12 mm below the pinch point
        pos = p["pinch_pos"]
        if self._phase == "approach":
            hover = cap_top + [0.0, 0.0, tip_below_pinch + self.hover_m]
            if np.linalg.norm(pos[:2] - hover[:2]) < 0.006 or self._phase_steps > 40:
                self._goto("press")
            return self._servo(p, hover, 0.0, close=True)
        # aim 1 cm below the cap's top: its full travel
        return self._servo(p, cap_top + [0.0, 0.0, tip_below_pinch - 0.01], 0.0, close=True)


class SlideExpert(_Expert):
    """Close the fingers, come down behind the block on the far side from the target, push it along the
    line through its centre, re-aimed every step (a block that turns or drifts off the line is steered
    back); if the fingers end up beside or ahead of the block, rise and line up again. A sloppy
    demonstrator misjudges where the target is and pushes the block beside it."""

    task = "slide"
    sloppy = (0.15, (0.03, 0.05))
    push_z = 0.022
    """Pinch height while pushing: the fingertips 1 cm above the floor."""
    finger_half_m = 0.011
    """Half the closed finger pair's width: the contact face's distance from the pinch point."""

    def _act(self, p: dict, s: dict) -> np.ndarray:
        pos = p["pinch_pos"].astype(np.float64)
        block = s["red_pos"].astype(np.float64)
        to_target = s["target"][:2].astype(np.float64) + self._bias[:2] - block[:2]
        distance = float(np.linalg.norm(to_target))
        direction = to_target / max(distance, 1e-6)
        reach = self._support(s, -direction)  # the block's extent towards the pusher
        contact = block[:2] - (reach + self.finger_half_m) * direction
        rel = pos[:2] - block[:2]
        along = float(rel @ direction)
        lateral = float(np.linalg.norm(rel - along * direction))
        hover_z = max(0.07, float(block[2] + s["red_half_extents"][2]) + 0.045)
        if self._phase == "approach":
            behind = contact - 0.02 * direction
            if np.linalg.norm(pos[:2] - behind) < 0.01 or self._phase_steps > 40:
                self._goto("descend")
            return self._servo(p, np.array([*behind, hover_z]), 0.0, close=True)
        if self._phase == "descend":
            behind = contact - 0.02 * direction
            if pos[2] < self.push_z + 0.006 or self._phase_steps > 20:
                self._goto("push")
            return self._servo(p, np.array([*behind, self.push_z]), 0.0, close=True)
        if lateral > 0.015 + 0.5 * reach or along > -0.5 * reach:  # beside or ahead of the block: line up again
            self._goto("approach")
            return self._servo(p, np.array([*pos[:2], hover_z]), 0.0, close=True)
        # a point on the line through the block's centre, ahead of the contact by what is left to go
        aim = contact + min(0.02, distance) * direction
        return self._servo(p, np.array([*aim, self.push_z]), 0.0, close=True)

    @staticmethod
    def _support(s: dict, direction: np.ndarray) -> float:
        """How far the block's rotated bounding box reaches from its centre along horizontal `direction`."""
        yaw = float(quat_to_euler(s["red_quat"])[2])
        local = np.array([math.cos(yaw) * direction[0] + math.sin(yaw) * direction[1],
                          -math.sin(yaw) * direction[0] + math.cos(yaw) * direction[1]])
        return float(np.abs(local) @ s["red_half_extents"][:2])


EXPERTS = {cls.task: cls for cls in (LiftExpert, StackExpert, ClothExpert, ReachExpert, PushButtonExpert,
                                     SlideExpert)}
