"""How scripted demonstrators err: seeded, configurable noise and mistakes on all seven action dimensions.

A critic can only rank actions the data varies. The paper's people varied everything, including the
gripper; a scripted expert whose gripper command is exactly +/-1 by phase, and whose roll and pitch are
always steered to 0, teaches a critic that the action does not matter where it matters most (at grasp
and lift). `Mistakes` says what a demonstrator gets wrong, per episode attempt or per step, drawn from the
episode's seeded generator, so an episode is reproducible from its seed and its settings, which are
recorded on every episode (`EpisodeStart.policy_config_json`, NES column `policy_config_json`):

    mistakes = mistakes_from("counterfactual", early_close=0.3)   # a named profile, fields overridden
    expert = LiftExpert(seed=0, mistakes=mistakes)

Profiles: "paper" is the experts as they always were (Gaussian noise of 0.15 on the six velocity
commands, an exact gripper, sloppy aims, one attempt): the default of `flywheel actor`, so stores built
before keep meaning what they meant. "counterfactual" adds the gripper's mistakes (early, late and
spurious closes, drops followed by a re-grasp, a jittered command magnitude) and tilted, noisier
rotations: what `flywheel up` and the store build script use.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass


PROFILE_NAMES = ("paper", "counterfactual")


@dataclass(frozen=True)
class Mistakes:
    """What a scripted demonstrator gets wrong. Probabilities are per attempt unless they say per step."""

    profile: str = "paper"
    """The named profile these settings started from (recorded with them)."""
    translation_noise: float = 0.15
    """Std of the Gaussian noise on the x, y, z velocity commands (in action units, [-1, 1])."""
    rotation_noise: float = 0.15
    """Std of the Gaussian noise on the roll, pitch and yaw rate commands."""
    tilt_rad: float = 0.0
    """Each attempt aims roll and pitch at U(-tilt, tilt) instead of 0 (a hand that is not level)."""
    gripper_magnitude: tuple[float, float] = (1.0, 1.0)
    """Each step's gripper command is sign * U(low, high): the same open/close, a varied number."""
    spurious_toggle: float = 0.0
    """Per step: the gripper command flips for 1-3 steps (a twitch)."""
    early_close: float = 0.0
    """The fingers close during the descent, their tips 0.5-3 cm above the object's top (on air)."""
    late_close_steps: tuple[int, int] = (0, 0)
    """At the grasp point the fingers stay open for U{low..high} more steps before closing."""
    drop: float = 0.0
    """During the lift the fingers open for 3 steps after 1-15 lift steps: the object falls."""
    sloppy_probability: float | None = None
    """The attempt aims off the object (target) by `sloppy_offset_m` horizontally; None: the task expert's
    own (0.3; reach and push_button 0.2, slide 0.15)."""
    sloppy_offset_m: tuple[float, float] | None = None
    """Range of that offset, metres; None: the task expert's own (3-5 cm; reach 5-8, push_button 3.5-6; slide 3-5, of the
    target)."""
    max_attempts: int = 1
    """Attempts per episode: a grasp that closes on nothing, or a drop, starts the next one."""

    def __post_init__(self) -> None:
        if self.profile not in PROFILE_NAMES:
            raise ValueError(f"unknown mistakes profile {self.profile!r}; known: {', '.join(PROFILE_NAMES)}")
        for name in ("translation_noise", "rotation_noise", "tilt_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and 0.0 <= value <= 2.0):
                raise ValueError(f"{name} must be in [0, 2], got {value}")
        if self.tilt_rad > 0.5:
            raise ValueError(f"tilt_rad must be in [0, 0.5], got {self.tilt_rad}")
        for name in ("spurious_toggle", "early_close", "drop", "sloppy_probability"):
            value = getattr(self, name)
            if value is None and name == "sloppy_probability":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
        lo, hi = self._pair("gripper_magnitude", float)
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"gripper_magnitude must satisfy 0 < low <= high <= 1, got {self.gripper_magnitude}")
        lo, hi = self._pair("late_close_steps", int)
        if not 0 <= lo <= hi <= 50:
            raise ValueError(f"late_close_steps must satisfy 0 <= low <= high <= 50, got {self.late_close_steps}")
        if self.sloppy_offset_m is not None:
            lo, hi = self._pair("sloppy_offset_m", float)
            if not 0.0 <= lo <= hi <= 0.2:
                raise ValueError(f"sloppy_offset_m must satisfy 0 <= low <= high <= 0.2, got {self.sloppy_offset_m}")
        if isinstance(self.max_attempts, bool) or not isinstance(self.max_attempts, int) or not 1 <= self.max_attempts <= 10:
            raise ValueError(f"max_attempts must be an integer in [1, 10], got {self.max_attempts!r}")

    def _pair(self, name: str, kind: type) -> tuple:
        value = getattr(self, name)
        if not isinstance(value, (tuple, list)) or len(value) != 2 or any(isinstance(v, bool) for v in value):
            raise ValueError(f"{name} must be a (low, high) pair, got {value!r}")
        try:
            pair = tuple(kind(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a (low, high) pair of numbers, got {value!r}") from None
        if kind is int and pair != tuple(value):
            raise ValueError(f"{name} must be whole numbers, got {value!r}")
        object.__setattr__(self, name, pair)
        return pair

    def to_json_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    def with_task_defaults(self, probability: float, offset_m: tuple[float, float]) -> Mistakes:
        """These settings with a task expert's own sloppiness where they leave it to the task (None)."""
        return dataclasses.replace(
            self, sloppy_probability=probability if self.sloppy_probability is None else self.sloppy_probability,
            sloppy_offset_m=offset_m if self.sloppy_offset_m is None else self.sloppy_offset_m)


PROFILES: dict[str, Mistakes] = {
    "paper": Mistakes(),
    "counterfactual": Mistakes(
        profile="counterfactual", rotation_noise=0.3, tilt_rad=0.25, gripper_magnitude=(0.3, 1.0),
        spurious_toggle=0.005, early_close=0.15, late_close_steps=(0, 6), drop=0.15, max_attempts=3),
}


def mistakes_from(profile: str = "paper", **overrides) -> Mistakes:
    """The named profile with `overrides` applied; ValueError for an unknown profile or field."""
    if profile not in PROFILES:
        raise ValueError(f"unknown mistakes profile {profile!r}; known: {', '.join(PROFILES)}")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(Mistakes)} - {"profile"}
    if unknown:
        raise ValueError(f"unknown mistakes setting {sorted(unknown)[0]!r}")
    return dataclasses.replace(PROFILES[profile], **overrides)


def parse_mistakes(text: str) -> Mistakes:
    """`PROFILE[,FIELD=VALUE...]` (values as JSON, e.g. `counterfactual,drop=0.3,late_close_steps=[2,8]`)."""
    profile, *items = [part.strip() for part in text.split(",") if part.strip()] or ["paper"]
    overrides: dict[str, object] = {}
    for item in _rejoin_lists(items):
        name, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"{item!r}: expected FIELD=VALUE")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            raise ValueError(f"{item!r}: the value is not a number or a [low, high] list") from None
        overrides[name.strip()] = tuple(value) if isinstance(value, list) else value
    return mistakes_from(profile, **overrides)


def _rejoin_lists(items: list[str]) -> list[str]:
    """Undo the split inside `[a,b]` values."""
    out: list[str] = []
    for item in items:
        if out and out[-1].count("[") > out[-1].count("]"):
            out[-1] += "," + item
        else:
            out.append(item)
    return out
