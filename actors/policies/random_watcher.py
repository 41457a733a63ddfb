"""random_watcher: wanders the pinch point between random workspace targets and opens and closes
the gripper at random, to cover the state space (the sketching paper's exploratory data source)."""

from __future__ import annotations

import numpy as np

from actors.cage.configs import WORKSPACE_HIGH, WORKSPACE_LOW
from actors.cage.env import ROTATION_LIMITS_RAD, unpack_proprio
from actors.policies.base import servo_action


class RandomWatcher:
    name = "random_watcher"

    def __init__(self, seed: int = 0, toggle_probability: float = 0.08, retarget_probability: float = 0.05) -> None:
        self._toggle_p = toggle_probability
        self._retarget_p = retarget_probability
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._closed = False
        self._new_target()

    def _new_target(self) -> None:
        self._target = self._rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
        self._yaw = float(self._rng.uniform(-ROTATION_LIMITS_RAD[2], ROTATION_LIMITS_RAD[2]))
        self._gain = float(self._rng.uniform(0.3, 1.0))

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        p = unpack_proprio(observation["proprio"])
        if np.linalg.norm(p["pinch_pos"] - self._target) < 0.01 or self._rng.random() < self._retarget_p:
            self._new_target()
        if self._rng.random() < self._toggle_p:
            self._closed = not self._closed
        action = servo_action(p["pinch_pos"], p["pinch_euler"], self._target, self._yaw, self._closed, self._gain)
        action[:6] += self._rng.normal(0.0, 0.1, 6).astype(np.float32)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
