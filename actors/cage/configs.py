"""Scene configurations: what is in the basket at the start of an episode.

A `SceneConfig` fully determines an episode's initial state (together with the physics, which is
deterministic). Configurations are drawn by `sample_config` from one of four conditions:

- ``train`` / ``normal``: the training distribution (``normal`` is the evaluation set drawn from it);
- ``hard``: smaller, flatter or elongated objects, placed anywhere including near walls and corners;
- ``unseen``: compound shapes (L-block, T-block, dumbbell) that ``train``/``normal``/``hard`` never
  produce.

(push_button and slide draw their own scenes: `_button_config`, `_slide_config`.)

`eval_configs(task, condition_set)` gives the fixed 10 initial conditions of an evaluation set, and
`config_hash` a stable identity for a configuration (sha256 of its canonical JSON).

Frames and units: metres, radians; the basket floor's top surface is z = 0 and its inner area is
x, y in [-BASKET_HALF_M, BASKET_HALF_M].
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np

BASKET_HALF_M = 0.175
"""Half the inner side of the 35 x 35 cm basket."""

WORKSPACE_LOW = (-0.175, -0.175, 0.012)
WORKSPACE_HIGH = (0.175, 0.175, 0.162)
"""Pinch-point workspace (m): 35 x 35 x 15 cm above the basket floor."""

BASE_RGB = {"red": (0.80, 0.12, 0.10), "green": (0.15, 0.70, 0.18), "blue": (0.12, 0.25, 0.80)}

RIGID_SHAPES = ("box", "cylinder", "sphere", "capsule")
"""Shapes that train, normal and hard configurations use."""
UNSEEN_SHAPES = ("l_block", "t_block", "dumbbell")
"""Compound shapes used only by the unseen condition."""
SHAPES = RIGID_SHAPES + UNSEEN_SHAPES

TASK_NAMES = ("lift_green", "stack_green_on_red", "lift_cloth", "reach", "push_button", "slide")
"""In this order for good: an evaluation set's seeds depend on a task's index."""
CONDITIONS = ("train", "normal", "hard", "unseen")
EVAL_SETS = ("normal", "hard", "unseen")
EVAL_SET_SIZE = 10


@dataclasses.dataclass(frozen=True)
class ObjectConfig:
    """One rigid object.

    `size` depends on `shape` (all half-lengths, m):
      box (hx, hy, hz); cylinder (radius, half_height); sphere (radius,);
      capsule (radius, half_length) lying along its local x;
      l_block (arm_half_length, arm_half_width, half_height): two arms along local +x and +y;
      t_block (bar_half_length, half_width, half_height): bar along x, stem along -y;
      dumbbell (end_radius, bar_radius, half_length) lying along local x.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    rgb: tuple[float, float, float]
    x: float
    y: float
    yaw: float
    density: float = 400.0
    """kg/m^3; light objects keep lifts within the gripper's squeeze force."""

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}")
        expected = {"sphere": 1, "cylinder": 2, "capsule": 2}.get(self.shape, 3)
        if len(self.size) != expected or min(self.size) <= 0:
            raise ValueError(f"{self.shape} needs {expected} positive sizes, got {self.size}")


@dataclasses.dataclass(frozen=True)
class ClothConfig:
    """A square cloth (flexcomp grid) lying flat on the basket floor."""

    count: int = 6
    """Vertices per side."""
    spacing_m: float = 0.025
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    rgb: tuple[float, float, float] = BASE_RGB["green"]

    @property
    def side_m(self) -> float:
        return (self.count - 1) * self.spacing_m


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Everything that varies between episodes. `objects` are always (red, green, blue) minus the
    green object when `cloth` replaces it (lift_cloth)."""

    task: str
    condition: str
    objects: tuple[ObjectConfig, ...]
    cloth: ClothConfig | None = None
    target: tuple[float, float, float] | None = None
    """reach: the marker's position (m); push_button: the button cap's top centre at rest (m); slide: the
    target square's centre on the floor (m, z = 0)."""
    gripper_start: tuple[float, float, float] = (0.0, 0.0, 0.13)

    def __post_init__(self) -> None:
        if self.task not in TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"unknown condition {self.condition!r}")

    def object(self, name: str) -> ObjectConfig | None:
        return next((o for o in self.objects if o.name == name), None)


def rest_height(obj: ObjectConfig) -> float:
    """Height (m) of the object's body origin above the floor when it rests as spawned."""
    if obj.shape in ("box", "l_block", "t_block"):
        return obj.size[2]
    if obj.shape == "cylinder":
        return obj.size[1]
    return obj.size[0]  # sphere, capsule, dumbbell: the (end) radius


def half_extents(obj: ObjectConfig) -> tuple[float, float, float]:
    """Axis-aligned half extents (m) of the object's bounding box in its own body frame."""
    s = obj.size
    if obj.shape == "box":
        return (s[0], s[1], s[2])
    if obj.shape == "cylinder":
        return (s[0], s[0], s[1])
    if obj.shape == "sphere":
        return (s[0], s[0], s[0])
    if obj.shape == "capsule":
        return (s[1] + s[0], s[0], s[0])
    if obj.shape == "dumbbell":
        return (s[2] + s[0], s[0], s[0])
    # l_block / t_block: origin at the bar's centre; extents are a bounding box about the origin
    return (s[0], s[0], s[2])


def footprint_radius(obj: ObjectConfig) -> float:
    hx, hy, _ = half_extents(obj)
    return math.hypot(hx, hy)


def config_to_dict(config: SceneConfig) -> dict:
    return dataclasses.asdict(config)


def config_hash(config: SceneConfig) -> str:
    """sha256 hex digest of the configuration's canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(config_to_dict(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# ----------------------------------------------------------------------------------------------
# Sampling


def _as_rng(rng_or_seed: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def _shade(rng: np.random.Generator, colour: str) -> tuple[float, float, float]:
    base = np.array(BASE_RGB[colour])
    rgb = np.clip(base + rng.uniform(-0.12, 0.12, 3), 0.02, 0.98)
    # keep the dominant channel dominant so "red" stays red
    dominant = int(np.argmax(base))
    rgb[dominant] = max(rgb[dominant], float(np.max(np.delete(rgb, dominant))) + 0.3)
    return tuple(round(float(v), 4) for v in np.clip(rgb, 0.0, 1.0))


def _sample_size(rng: np.random.Generator, shape: str, condition: str) -> tuple[float, ...]:
    """Sizes in metres. Grasp widths stay below the 10 cm finger opening."""
    u = rng.uniform
    if condition == "hard":  # small, flat or elongated
        if shape == "box":
            if rng.random() < 0.5:
                return (u(0.010, 0.016), u(0.010, 0.016), u(0.010, 0.016))
            return (u(0.035, 0.05), u(0.011, 0.015), u(0.012, 0.02))  # long bar
        if shape == "cylinder":
            return (u(0.010, 0.015), u(0.012, 0.03))
        if shape == "sphere":
            return (u(0.013, 0.017),)
        return (u(0.010, 0.013), u(0.03, 0.045))  # capsule
    if shape == "box":
        return (u(0.018, 0.028), u(0.018, 0.028), u(0.018, 0.03))
    if shape == "cylinder":
        return (u(0.018, 0.026), u(0.018, 0.03))
    if shape == "sphere":
        return (u(0.02, 0.026),)
    if shape == "capsule":
        return (u(0.015, 0.02), u(0.015, 0.03))
    if shape == "l_block":
        return (u(0.025, 0.035), u(0.011, 0.015), u(0.015, 0.022))
    if shape == "t_block":
        return (u(0.028, 0.036), u(0.011, 0.014), u(0.015, 0.022))
    return (u(0.018, 0.022), u(0.007, 0.009), u(0.025, 0.035))  # dumbbell


def _shape_choices(task: str, role: str, condition: str) -> tuple[str, ...]:
    if condition == "unseen":
        if task == "stack_green_on_red" and role == "red":
            return ("l_block", "t_block")  # flat-topped compound bases
        return UNSEEN_SHAPES
    if task == "stack_green_on_red":
        if role == "red":
            return ("box", "cylinder")  # flat top to stack on
        if role == "green":
            return ("box", "cylinder") if condition != "hard" else ("box", "cylinder", "capsule")
    return RIGID_SHAPES


def _stack_base_size(rng: np.random.Generator, shape: str, condition: str) -> tuple[float, ...]:
    """The red base in stacking: broad and low so a placed object stays."""
    u = rng.uniform
    scale = 0.8 if condition == "hard" else 1.0
    if shape == "box":
        return (u(0.028, 0.035) * scale, u(0.028, 0.035) * scale, u(0.015, 0.022))
    if shape == "cylinder":
        return (u(0.03, 0.036) * scale, u(0.015, 0.022))
    return _sample_size(rng, shape, condition)


def _place(rng: np.random.Generator, radii: list[float], condition: str) -> list[tuple[float, float]]:
    """Non-overlapping xy centres inside the basket. Rejection sampling, deterministic in rng."""
    for _ in range(5000):
        centres: list[tuple[float, float]] = []
        for radius in radii:
            wall_gap = 0.004 if condition == "hard" else 0.025
            lim = BASKET_HALF_M - radius - wall_gap
            if condition == "hard" and rng.random() < 0.6:
                # near a wall or in a corner
                xy = rng.uniform(lim - 0.03, lim, 2) * rng.choice([-1.0, 1.0], 2)
                if rng.random() < 0.5:
                    xy[rng.integers(2)] = rng.uniform(-lim, lim)
            else:
                xy = rng.uniform(-lim, lim, 2)
            ok = all(
                math.hypot(xy[0] - cx, xy[1] - cy) > radius + r2 + 0.012
                for (cx, cy), r2 in zip(centres, radii)
            )
            if not ok:
                break
            centres.append((round(float(xy[0]), 5), round(float(xy[1]), 5)))
        if len(centres) == len(radii):
            return centres
    raise RuntimeError("could not place objects")  # pragma: no cover - radii are small


def sample_config(
    task: str, rng_or_seed: np.random.Generator | int | None, condition: str = "train"
) -> SceneConfig:
    """Draw an initial condition of `task` from `condition` ("train", "normal", "hard", "unseen")."""
    if task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; expected one of {TASK_NAMES}")
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; expected one of {CONDITIONS}")
    rng = _as_rng(rng_or_seed)
    if task == "push_button":
        return _button_config(rng, condition)
    if task == "slide":
        return _slide_config(rng, condition)
    roles = ("red", "blue") if task == "lift_cloth" else ("red", "green", "blue")
    drafts = []
    for role in roles:
        shape = str(rng.choice(_shape_choices(task, role, condition)))
        if task == "stack_green_on_red" and role == "red":
            size = _stack_base_size(rng, shape, condition)
        else:
            size = _sample_size(rng, shape, condition)
        size = tuple(round(float(s), 5) for s in size)
        drafts.append((role, shape, size, _shade(rng, role), round(float(rng.uniform(-math.pi, math.pi)), 5)))

    cloth = None
    radii = []
    for role, shape, size, _, _ in drafts:
        probe = ObjectConfig(role, shape, size, (0, 0, 0), 0, 0, 0)
        radii.append(footprint_radius(probe))
    if task == "lift_cloth":
        count = 6  # 36 vertices: the cloth already costs ~10x the rigid scene's physics
        low, high = (0.02, 0.024) if condition == "hard" else (0.026, 0.032)
        spacing = round(float(rng.uniform(low, high)), 5)
        radii.insert(0, (count - 1) * spacing * 0.45)  # the cloth, laid first, as a circle; corners may overhang
    centres = _place(rng, radii, "normal" if condition == "unseen" else condition)
    if task == "lift_cloth":
        cx, cy = centres.pop(0)
        cloth = ClothConfig(
            count=count, spacing_m=spacing, x=cx, y=cy,
            yaw=round(float(rng.uniform(-math.pi / 4, math.pi / 4)), 5), rgb=_shade(rng, "green"),
        )
    objects = tuple(
        ObjectConfig(role, shape, size, rgb, cx, cy, yaw)
        for (role, shape, size, rgb, yaw), (cx, cy) in zip(drafts, centres)
    )
    target = None
    if task == "reach":
        lo, hi = np.array(WORKSPACE_LOW), np.array(WORKSPACE_HIGH)
        margin = np.array([0.03, 0.03, 0.0])
        t = rng.uniform(lo + margin + [0, 0, 0.05], hi - margin)
        target = tuple(round(float(v), 5) for v in t)
    return SceneConfig(task=task, condition=condition, objects=objects, cloth=cloth, target=target)


BUTTON_CAP_TOP_M = 0.026
"""push_button: height of the button cap's top at rest (housing top 1 cm + cap 1.6 cm)."""
BUTTON_HOUSING_RADIUS_M = 0.032


def _button_config(rng: np.random.Generator, condition: str) -> SceneConfig:
    """push_button: the basket holds only the button (like RLBench's push-button scene); "hard" puts
    it along a wall or in a corner; "unseen" draws from the normal placement (there is no shape to
    hold out)."""
    lim = BASKET_HALF_M - BUTTON_HOUSING_RADIUS_M - 0.005
    if condition == "hard":
        xy = rng.uniform(lim - 0.025, lim, 2) * rng.choice([-1.0, 1.0], 2)
        if rng.random() < 0.5:
            xy[rng.integers(2)] = rng.uniform(-lim, lim)
    else:
        xy = rng.uniform(-0.12, 0.12, 2)
    target = (round(float(xy[0]), 5), round(float(xy[1]), 5), BUTTON_CAP_TOP_M)
    return SceneConfig(task="push_button", condition=condition, objects=(), target=target)


SLIDE_PUSHER_CLEARANCE_M = 0.05
"""slide: room left behind the block (away from the target) for the closed fingers to push from."""


def _slide_block_size(rng: np.random.Generator, shape: str, condition: str) -> tuple[float, ...]:
    """Blocks that slide rather than roll or tip: flat boxes and upright cylinders (unseen: L/T-blocks)."""
    u = rng.uniform
    if condition == "hard":  # small, or a long bar that turns when pushed off its centre
        if shape == "box":
            if rng.random() < 0.5:
                return (u(0.012, 0.016), u(0.012, 0.016), u(0.012, 0.016))
            return (u(0.035, 0.045), u(0.012, 0.015), u(0.012, 0.018))
        return (u(0.012, 0.016), u(0.012, 0.02))  # cylinder
    if shape == "box":
        return (u(0.018, 0.025), u(0.018, 0.025), u(0.015, 0.022))
    if shape == "cylinder":
        return (u(0.018, 0.024), u(0.015, 0.022))
    return _sample_size(rng, shape, condition)  # l_block, t_block


def _slide_config(rng: np.random.Generator, condition: str) -> SceneConfig:
    """slide: the red block and a target square 10-18 cm away (hard: 15-22 cm, block or target near a
    wall); there must be room behind the block, on the far side from the target, to push from."""
    from actors.cage.tasks import SLIDE_TARGET_HALF_M

    shapes = ("l_block", "t_block") if condition == "unseen" else ("box", "cylinder")
    shape = str(rng.choice(shapes))
    size = tuple(round(float(s), 5) for s in _slide_block_size(rng, shape, condition))
    rgb, yaw = _shade(rng, "red"), round(float(rng.uniform(-math.pi, math.pi)), 5)
    radius = footprint_radius(ObjectConfig("red", shape, size, (0, 0, 0), 0, 0, 0))
    near, far = (0.15, 0.22) if condition == "hard" else (0.10, 0.18)
    target_lim = BASKET_HALF_M - SLIDE_TARGET_HALF_M - 0.01
    for _ in range(5000):
        lim = BASKET_HALF_M - radius - 0.01
        if condition == "hard" and rng.random() < 0.6:  # the target along a wall or in a corner
            target = rng.uniform(target_lim - 0.03, target_lim, 2) * rng.choice([-1.0, 1.0], 2)
            if rng.random() < 0.5:
                target[rng.integers(2)] = rng.uniform(-target_lim, target_lim)
        else:
            target = rng.uniform(-target_lim, target_lim, 2)
        angle, distance = rng.uniform(-math.pi, math.pi), rng.uniform(near, far)
        direction = np.array([math.cos(angle), math.sin(angle)])
        block = target - distance * direction
        pusher = block - (radius + SLIDE_PUSHER_CLEARANCE_M) * direction
        if np.all(np.abs(block) <= lim) and np.all(np.abs(pusher) <= BASKET_HALF_M - 0.012):
            break
    else:  # pragma: no cover - the ranges leave plenty of room
        raise RuntimeError("could not place the slide block")
    red = ObjectConfig("red", shape, size, rgb, round(float(block[0]), 5), round(float(block[1]), 5), yaw)
    return SceneConfig(task="slide", condition=condition, objects=(red,),
                       target=(round(float(target[0]), 5), round(float(target[1]), 5), 0.0))


_EVAL_SEED_BASE = {"normal": 10_000, "hard": 20_000, "unseen": 30_000}


def eval_configs(task: str, condition_set: str) -> list[SceneConfig]:
    """The fixed `EVAL_SET_SIZE` initial conditions of an evaluation set ("normal", "hard",
    "unseen") for `task`. Deterministic: the same list on every call and machine."""
    if condition_set not in EVAL_SETS:
        raise ValueError(f"unknown evaluation set {condition_set!r}; expected one of {EVAL_SETS}")
    task_offset = TASK_NAMES.index(task) * 1000
    base = _EVAL_SEED_BASE[condition_set] + task_offset
    return [sample_config(task, base + i, condition_set) for i in range(EVAL_SET_SIZE)]
