"""The simulated intervener: the learner's policy drives, a scripted expert takes over when it goes wrong.

The paper's 7M steps held 1.1M of interactive teleoperation: people watching the agent, taking over when
it went wrong, correcting it and handing it back. Those corrections are actions at the agent's own
states that differ from the agent's: the counterfactuals a critic needs. Here the task's scripted expert
stands in for the person (`flywheel actor --policy intervene:<name>`): the base policy (the learner's
`agent:<name>`) drives; the expert takes over when

- progress has not risen by `min_gain` over the last `stall_steps` steps (stuck),
- progress fell `fall` below the episode's best so far (the object dropped, knocked away),
- or at a random moment (`random_probability` per step the policy drives),

drives for U{hold_steps} steps from a fresh start of its state machine, then hands back. Every step
records who acted (`acted_by`: POLICY, or HUMAN for the intervener's steps, as a person's would be
through `flywheel teleop intervene`), and an episode in which it took over is typed `intervention`
(the actor holds the episode's messages until its end to know). The base policy is asked every step,
even while the expert drives, so a recurrent policy keeps its state. `settings()` records the rules and
that the intervener was simulated, so SQL can tell these episodes from a person's.

    intervener = SimulatedIntervener(agent, expert_factory, progress=lambda: env.task.progress(env.state()))
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from actors.policies.base import Policy
from wire.messages import Actor


@dataclass(frozen=True)
class InterventionRules:
    """When the simulated intervener takes over and for how long."""

    stall_steps: int = 25
    """Take over when progress has not risen by `min_gain` over this many steps of the policy's."""
    min_gain: float = 0.02
    """Progress the policy must add within `stall_steps` (progress lies in [0, 1])."""
    fall: float = 0.15
    """Take over when progress falls this far below the episode's best so far."""
    random_probability: float = 0.01
    """Per step the policy drives: take over at a random moment."""
    hold_steps: tuple[int, int] = (10, 30)
    """The expert drives U{low..high} steps, then hands back."""
    warmup_steps: int = 5
    """No takeover in an episode's first steps."""
    max_interventions: int = 4
    """Takeovers per episode at most."""
    done_progress: float = 0.99
    """No stall takeover once progress reaches this (the task is done: nothing left to gain)."""

    def __post_init__(self) -> None:
        for name in ("stall_steps", "warmup_steps", "max_interventions"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 10_000:
                raise ValueError(f"{name} must be an integer in [0, 10000], got {value!r}")
        for name in ("min_gain", "fall", "random_probability", "done_progress"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and 0 <= value <= 1):
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        low, high = self.hold_steps
        if not (isinstance(low, int) and isinstance(high, int) and 1 <= low <= high <= 10_000):
            raise ValueError(f"hold_steps must satisfy 1 <= low <= high, got {self.hold_steps!r}")


def parse_rules(text: str) -> InterventionRules:
    """`flywheel actor --intervention-rules`: a JSON object of `InterventionRules` fields, the rest as defaults,
    e.g. '{"hold_steps": [20, 60], "stall_steps": 40}'. ValueError, naming the field, for anything else."""
    try:
        given = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"intervention rules are a JSON object, e.g. '{{\"hold_steps\": [20, 60]}}': {e}") from None
    if not isinstance(given, dict):
        raise ValueError(f"intervention rules are a JSON object of fields, not {type(given).__name__}")
    fields = {f.name for f in dataclasses.fields(InterventionRules)}
    unknown = sorted(set(given) - fields)
    if unknown:
        raise ValueError(f"unknown intervention rule(s) {unknown}; the rules are {sorted(fields)}")
    if "hold_steps" in given:
        hold = given["hold_steps"]
        if not (isinstance(hold, list) and len(hold) == 2):
            raise ValueError(f"hold_steps is [low, high], got {hold!r}")
        given["hold_steps"] = tuple(hold)
    return InterventionRules(**given)


class SimulatedIntervener:
    """A `Policy` with `acted_by`: the base policy, or the expert while it has taken over."""

    def __init__(self, base: Policy, make_expert: Callable[[int], Policy], progress: Callable[[], float],
                 rules: InterventionRules | None = None) -> None:
        self.base = base
        self.make_expert = make_expert
        self.progress = progress
        self.rules = rules or InterventionRules()
        self.acted_by = Actor.POLICY
        self.interventions = 0
        """Takeovers in the current episode."""
        self.reasons: list[str] = []
        """Why each takeover of the current episode happened: stall, fall or random."""
        self._expert: Policy | None = None
        self._expert_steps_left = 0

    @property
    def name(self) -> str:
        return self.base.name

    @property
    def version(self) -> int:
        return getattr(self.base, "version", 0)

    def settings(self) -> dict:
        expert = self.make_expert(0)
        own = expert.settings() if callable(getattr(expert, "settings", None)) else {"policy": expert.name}
        driver = self.base.settings() if callable(getattr(self.base, "settings", None)) else {"policy": self.base.name}
        return {"policy": "intervene", "driver": driver, "intervener": "simulated", "expert": own,
                "rules": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.rules).items()}}

    def reset(self, seed: int) -> None:
        self.base.reset(seed)
        self._seed = seed
        self._rng = np.random.default_rng([seed, 0x1A7E])  # its own stream: the base policy's stays as it was
        self._step = 0
        self._best = -math.inf
        self._recent: deque[float] = deque(maxlen=self.rules.stall_steps + 1)
        self._expert, self._expert_steps_left = None, 0
        self.interventions, self.reasons = 0, []
        self.acted_by = Actor.POLICY

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        progress = float(self.progress())
        policy_action = np.asarray(self.base.act(observation), np.float32)  # every step: it keeps its state
        self._step += 1
        if self._expert is not None:
            action = self._expert.act(observation)
            self._expert_steps_left -= 1
            if self._expert_steps_left <= 0:  # hand back; judge the policy afresh from here
                self._expert = None
                self._best, self._recent = progress, deque([progress], maxlen=self.rules.stall_steps + 1)
            self.acted_by = Actor.HUMAN
            return np.asarray(action, np.float32)
        reason = self._takeover_reason(progress)
        if reason is None:
            self.acted_by = Actor.POLICY
            return policy_action
        self.interventions += 1
        self.reasons.append(reason)
        self._expert = self.make_expert(self._seed * 16 + self.interventions)
        self._expert.reset(self._seed * 16 + self.interventions)
        low, high = self.rules.hold_steps
        self._expert_steps_left = int(self._rng.integers(low, high + 1)) - 1
        self.acted_by = Actor.HUMAN
        return np.asarray(self._expert.act(observation), np.float32)

    def _takeover_reason(self, progress: float) -> str | None:
        """Why the expert takes over now, or None; updates the progress history of the policy's steps."""
        r = self.rules
        self._best = max(self._best, progress)
        self._recent.append(progress)
        if self._step <= r.warmup_steps or self.interventions >= r.max_interventions:
            return None
        if progress < self._best - r.fall:
            return "fall"
        stalled = len(self._recent) > r.stall_steps and max(self._recent) - self._recent[0] < r.min_gain
        if stalled and progress < r.done_progress:
            return "stall"
        if r.random_probability > 0 and self._rng.random() < r.random_probability:
            return "random"
        return None
