"""Oracle sketcher: simulated annotators who draw reward sketches from the privileged progress measure.

Stands in for the people of Sec. II-C of the sketching paper. What the paper observes of real
annotators is what the oracle reproduces: "high agreement between annotators on the relative quality
of timesteps within an episode" but no agreement "in the overall scale of the sketched rewards", and
successful frames drawn "high enough to reach the green area" (Fig. 2).

Each annotator has a fixed style (`AnnotatorStyle`, drawn from the annotator's id):
  - unsuccessful steps are drawn in a band [floor, ceiling] below the green area, through a monotone
    warp p ** gamma of the progress p, so two annotators agree on order but not on scale or offset;
  - successful steps are drawn inside the green area, from `green_floor` (> green_area) rising to 1 with
    the progress above the task's success level;
  - every step gets bounded jitter U[-jitter, jitter], drawn from a seed fixed per (episode, annotator).

Order guarantee (tested): within one sketch, any two unsuccessful steps whose warped values differ by
more than 2 * jitter / (ceiling - floor), and any two successful ones whose progress differs by more
than 2 * jitter * success_span / (1 - green_floor), keep their order, and every successful step is
drawn above every unsuccessful one.

Pure functions: the same (progress, success, episode key, annotator) always gives the same sketch.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

GREEN_AREA = 0.85
"""Lower edge of the sketch UI's green area: the sketches' success threshold tau_s (Sec. II-D)."""

SUCCESS_PROGRESS = 0.95
"""The cage's progress measure is at least this whenever the task's success predicate holds."""

JITTER = 0.02
"""Half width of the per-step uniform jitter, in sketch units."""


@dataclass(frozen=True)
class AnnotatorStyle:
    """How one annotator maps perceived progress to the sketch's [0, 1] scale."""

    floor: float  # sketch value of an unsuccessful step with progress 0
    ceiling: float  # sketch value an unsuccessful step approaches as progress reaches 1
    gamma: float  # warp exponent of progress below the green area (monotone for any gamma > 0)
    green_floor: float  # sketch value of a successful step at SUCCESS_PROGRESS
    jitter: float = JITTER

    def __post_init__(self) -> None:
        if not 0.0 <= self.floor < self.ceiling:
            raise ValueError(f"need 0 <= floor < ceiling, got {self.floor}, {self.ceiling}")
        if not self.ceiling + self.jitter < GREEN_AREA < self.green_floor - self.jitter:
            raise ValueError("unsuccessful steps must stay below the green area and successful ones inside it")
        if not self.green_floor < 1.0 or self.gamma <= 0 or self.jitter < 0:
            raise ValueError(f"invalid style {self}")


def _seed(*parts: object) -> int:
    """A 64-bit seed from any strings/ints: stable across processes (unlike hash())."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little")


def annotator_style(annotator: int | str) -> AnnotatorStyle:
    """The fixed style of `annotator`: floor 0-0.1, ceiling 0.55-0.78, gamma 0.6-1.6, green floor 0.88-0.94."""
    rng = np.random.default_rng(_seed("annotator", annotator))
    return AnnotatorStyle(
        floor=float(rng.uniform(0.0, 0.1)),
        ceiling=float(rng.uniform(0.55, 0.78)),
        gamma=float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))),
        green_floor=float(rng.uniform(0.88, 0.94)),
    )


def oracle_sketch(
    progress: np.ndarray,
    episode_key: str,
    annotator: int | str,
    success: np.ndarray | None = None,
    style: AnnotatorStyle | None = None,
) -> np.ndarray:
    """One annotator's sketch of one episode: float32 (T,) in [0, 1].

    progress: (T,) the task's privileged progress in [0, 1] (NaN is not allowed: no measure, no oracle).
    episode_key: identifies the episode (its id); with `annotator` it seeds the jitter.
    success: (T,) per-step success (e.g. `env_success`); where None, success is progress >= SUCCESS_PROGRESS.
    style: overrides `annotator_style(annotator)`.
    """
    p = np.asarray(progress, np.float64)
    if p.ndim != 1 or not np.isfinite(p).all() or ((p < 0) | (p > 1)).any():
        raise ValueError("progress must be a finite (T,) array in [0, 1]")
    succ = (p >= SUCCESS_PROGRESS) if success is None else np.asarray(success).astype(bool)
    if succ.shape != p.shape:
        raise ValueError(f"success has shape {succ.shape}, progress {p.shape}")
    style = style or annotator_style(annotator)
    below = style.floor + (style.ceiling - style.floor) * p**style.gamma
    # successful steps: progress in [SUCCESS_PROGRESS, 1] spans the green area [green_floor, 1]
    above_frac = np.clip((p - SUCCESS_PROGRESS) / (1.0 - SUCCESS_PROGRESS), 0.0, 1.0)
    # leave room for the jitter at the top so clipping at 1 cannot merge distinct values
    above = style.green_floor + (1.0 - style.jitter - style.green_floor) * above_frac
    rng = np.random.default_rng(_seed("sketch", episode_key, annotator))
    jitter = rng.uniform(-style.jitter, style.jitter, size=p.shape)
    sketch = np.where(succ, above, below) + jitter
    return np.clip(sketch, 0.0, 1.0).astype(np.float32)


def oracle_sketches(
    progress: np.ndarray,
    episode_key: str,
    annotators: tuple[int | str, ...],
    success: np.ndarray | None = None,
) -> list[np.ndarray]:
    """The sketches of several annotators for one episode (one per annotator, in order)."""
    return [oracle_sketch(progress, episode_key, a, success) for a in annotators]
