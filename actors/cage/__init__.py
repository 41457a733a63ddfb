"""The simulated cage: a floating two-finger gripper over a basket of three objects (or a cloth).

Importing this package registers the gymnasium ids in `GYM_IDS`.
"""

from actors.cage.configs import (
    EVAL_SETS,
    ClothConfig,
    ObjectConfig,
    SceneConfig,
    config_hash,
    eval_configs,
    sample_config,
)
from actors.cage.env import (
    CONTROL_PERIOD_S,
    PRIVILEGED_LAYOUT,
    PROPRIO_LAYOUT,
    CageEnv,
    unpack_privileged,
    unpack_proprio,
)
from actors.cage.scene import CAMERA_SHAPES, build_mjcf
from actors.cage.tasks import TASKS, CageState

GYM_IDS = {
    "lift_green": "flywheel/LiftGreen-v0",
    "stack_green_on_red": "flywheel/StackGreenOnRed-v0",
    "lift_cloth": "flywheel/LiftCloth-v0",
    "reach": "flywheel/Reach-v0",
    "push_button": "flywheel/PushButton-v0",
    "slide": "flywheel/Slide-v0",
}
"""gymnasium id of each task (no TimeLimit wrapper: CageEnv ends its own episodes)."""


def _register() -> None:
    import gymnasium as gym

    for task, env_id in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="actors.cage.env:CageEnv", kwargs={"task": task})


_register()

__all__ = [
    "CAMERA_SHAPES", "CONTROL_PERIOD_S", "EVAL_SETS", "GYM_IDS", "PRIVILEGED_LAYOUT", "PROPRIO_LAYOUT",
    "TASKS", "CageEnv", "CageState", "ClothConfig", "ObjectConfig", "SceneConfig", "build_mjcf",
    "config_hash", "eval_configs", "sample_config", "unpack_privileged", "unpack_proprio",
]
