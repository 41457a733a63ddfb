"""A Reverb-style rate limiter for online runs: sampled sequences per inserted time step, with a tolerance.

Reverb's `SampleToInsertRatio(samples_per_insert, min_size_to_sample, error_buffer)` keeps
`inserts * samples_per_insert - samples` inside `[offset - error_buffer, offset + error_buffer]` with
`offset = samples_per_insert * min_size_to_sample`, blocking whichever side runs ahead. Here only the
sampling side can wait: inserts are robot episodes, and an actor is never held back for the learner
(its data would pile up in its spool, or be lost with the robot's time). So the learner may take an
update of n rows when

    inserted >= min_steps_to_sample   and   sampled + n <= samples_per_insert * (inserted - min_steps_to_sample) + tolerance

with `inserted` the time steps durable in NES that the learner's sampler can draw from, and
`sampled` the rows already trained on: `learner.steps * batch_size`, which checkpoints restore, so a
restarted learner keeps its ratio. If the actors run ahead, the learner simply never waits.

    limit = RateLimit(samples_per_insert=8.0, min_steps_to_sample=1000, tolerance=256)
    if can_sample(limit, inserted=steps_in_nes, sampled=learner.steps * 32, n=32):
        learner.step(batch)
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RateLimit:
    """Samples (sequences) per inserted step, a warm-up size and a tolerance; validated on construction."""

    samples_per_insert: float
    """Target sampled sequences (batch rows) per time step inserted into NES, e.g. 8.0."""
    min_steps_to_sample: int = 1
    """Inserted steps before the first sample (Reverb's min_size_to_sample)."""
    tolerance: float = 0.0
    """Samples the learner may run ahead of the exact ratio (Reverb's error_buffer), e.g. a few batches."""

    def __post_init__(self) -> None:
        if not (isinstance(self.samples_per_insert, (int, float)) and math.isfinite(self.samples_per_insert)
                and self.samples_per_insert > 0):
            raise ValueError(f"samples_per_insert must be positive and finite, got {self.samples_per_insert!r}")
        if isinstance(self.min_steps_to_sample, bool) or not isinstance(self.min_steps_to_sample, int) \
                or self.min_steps_to_sample < 1:
            raise ValueError(f"min_steps_to_sample must be an integer >= 1, got {self.min_steps_to_sample!r}")
        if not (isinstance(self.tolerance, (int, float)) and math.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(f"tolerance must be finite and >= 0, got {self.tolerance!r}")


def samples_allowed(limit: RateLimit, inserted: int, sampled: int) -> int:
    """How many more samples the limit allows now (>= 0)."""
    if inserted < limit.min_steps_to_sample:
        return 0
    budget = limit.samples_per_insert * (inserted - limit.min_steps_to_sample) + limit.tolerance - sampled
    return max(0, math.floor(budget + 1e-9))  # 1e-9: a ratio like 0.1 * 30 must give 3, not 2


def can_sample(limit: RateLimit, inserted: int, sampled: int, n: int) -> bool:
    """True if n more samples keep `sampled` within the ratio's tolerance of `inserted`."""
    return n <= samples_allowed(limit, inserted, sampled)


def inserts_needed(limit: RateLimit, sampled: int, n: int) -> int:
    """The fewest inserted steps at which n more samples are allowed (what a waiting learner waits for)."""
    over = sampled + n - limit.tolerance
    return limit.min_steps_to_sample + max(0, math.ceil(over / limit.samples_per_insert - 1e-9))
