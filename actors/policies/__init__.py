"""Policies that act in the cage: random_watcher and the scripted task experts.

    policy = make_policy("expert", task="lift_green", seed=0)
"""

from __future__ import annotations

from actors.policies.base import Policy
from actors.policies.experts import EXPERTS, ClothExpert, LiftExpert, ReachExpert, StackExpert
from actors.policies.random_watcher import RandomWatcher

POLICY_NAMES = ("random_watcher", "expert")
AGENT_PREFIX = "agent:"
"""`agent:<name>` runs the learner's policy <name>, received over the bus (actors.policies.agent)."""


def make_policy(name: str, task: str, seed: int = 0) -> Policy:
    """A policy by name for `task`; "expert" is the task's scripted expert."""
    if name == "random_watcher":
        return RandomWatcher(seed=seed)
    if name == "expert":
        if task not in EXPERTS:
            raise ValueError(f"no expert for task {task!r}; experts exist for {tuple(EXPERTS)}")
        return EXPERTS[task](seed=seed)
    raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")


__all__ = [
    "AGENT_PREFIX", "EXPERTS", "POLICY_NAMES", "ClothExpert", "LiftExpert", "Policy", "RandomWatcher", "ReachExpert",
    "StackExpert", "make_policy",
]
