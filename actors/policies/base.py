"""The policy interface and the servo helper that scripted policies share.

Calling loop::

    policy = make_policy("expert", task="lift_green", seed=0)
    policy.reset(seed=episode_seed)
    obs, info = env.reset(seed=episode_seed)
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from actors.cage.env import CONTROL_PERIOD_S, MAX_ANGULAR_SPEED_RAD_S, MAX_LINEAR_SPEED_M_S, ROTATION_LIMITS_RAD


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, seed: int) -> None:
        """Start a new episode; all randomness of the episode derives from `seed`."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """float32 (7,) action in [-1, 1] (see actors.cage.env for its layout)."""


def wrap_angle(angle: float) -> float:
    """Into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def servo_action(
    pinch_pos: np.ndarray,
    pinch_euler: np.ndarray,
    target_pos: np.ndarray,
    target_yaw: float,
    close: bool,
    gain: float = 0.8,
    roll_pitch: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """P-control of the pinch point to `target_pos` with roll, pitch = `roll_pitch` (level by default) and
    yaw = `target_yaw`.

    The gain is per control step: 1.0 would ask to cover the whole error in one step (saturating
    at the maximum speed)."""
    step_lin = MAX_LINEAR_SPEED_M_S * CONTROL_PERIOD_S  # m per step at full command
    step_ang = MAX_ANGULAR_SPEED_RAD_S * CONTROL_PERIOD_S
    yaw_limit = ROTATION_LIMITS_RAD[2]
    roll_limit, pitch_limit = ROTATION_LIMITS_RAD[0], ROTATION_LIMITS_RAD[1]
    target_euler = np.array([float(np.clip(roll_pitch[0], -roll_limit, roll_limit)),
                             float(np.clip(roll_pitch[1], -pitch_limit, pitch_limit)),
                             float(np.clip(target_yaw, -yaw_limit, yaw_limit))])
    euler_error = np.array([wrap_angle(t - c) for t, c in zip(target_euler, pinch_euler)])
    action = np.empty(7, dtype=np.float32)
    action[:3] = np.clip(gain * (np.asarray(target_pos) - pinch_pos) / step_lin, -1, 1)
    action[3:6] = np.clip(gain * euler_error / step_ang, -1, 1)
    action[6] = 1.0 if close else -1.0
    return action

