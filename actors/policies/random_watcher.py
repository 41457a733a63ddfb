"""random_watcher: wanders the pinch point between random workspace targets and opens and closes
the gripper at random, to cover the state space (the sketching paper's exploratory data source).

Of a `Mistakes` profile it takes what varies the action beyond its own randomness: `tilt_rad` (each
target is held at a random roll and pitch instead of level) and `gripper_magnitude` (the open/close
command's size); the "paper" profile leaves it as it always was."""

from __future__ import annotations

import numpy as np

from actors.cage.configs import WORKSPACE_HIGH, WORKSPACE_LOW
from actors.cage.env import ROTATION_LIMITS_RAD, unpack_proprio
from actors.policies.base import servo_action
from actors.policies.mistakes import Mistakes


class RandomWatcher:
    name = "random_watcher"

    noise = 0.1
    """Std of the Gaussian noise on the six velocity commands."""

    def __init__(self, seed: int = 0, toggle_probability: float = 0.08, retarget_probability: float = 0.05,
                 mistakes: Mistakes | None = None) -> None:
        self._toggle_p = toggle_probability
        self._retarget_p = retarget_probability
        self.mistakes = mistakes or Mistakes()
        self.reset(seed)

    def settings(self) -> dict:
        """What the episode records about this policy (EpisodeStart.policy_config_json)."""
        m = self.mistakes
        return {"policy": self.name, "profile": m.profile, "toggle_probability": self._toggle_p,
                "retarget_probability": self._retarget_p, "noise": self.noise, "tilt_rad": m.tilt_rad,
                "gripper_magnitude": list(m.gripper_magnitude)}

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._closed = False
        self._new_target()

    def _new_target(self) -> None:
        self._target = self._rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
        self._yaw = float(self._rng.uniform(-ROTATION_LIMITS_RAD[2], ROTATION_LIMITS_RAD[2]))
        self._gain = float(self._rng.uniform(0.3, 1.0))
        tilt = self.mistakes.tilt_rad  # drawn only when on: the "paper" watcher's episodes stay as they were
        self._tilt = tuple(self._rng.uniform(-tilt, tilt, 2)) if tilt > 0 else (0.0, 0.0)

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        p = unpack_proprio(observation["proprio"])
        if np.linalg.norm(p["pinch_pos"] - self._target) < 0.01 or self._rng.random() < self._retarget_p:
            self._new_target()
        if self._rng.random() < self._toggle_p:
            self._closed = not self._closed
        action = servo_action(p["pinch_pos"], p["pinch_euler"], self._target, self._yaw, self._closed, self._gain,
                              self._tilt)
        action[:6] += self._rng.normal(0.0, self.noise, 6).astype(np.float32)
        low, high = self.mistakes.gripper_magnitude
        if low < 1.0:
            action[6] *= np.float32(self._rng.uniform(low, high))
        return np.clip(action, -1.0, 1.0).astype(np.float32)
