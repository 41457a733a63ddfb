"""Policies that act in the cage: random_watcher and the scripted task experts.

    policy = make_policy("expert", task="lift_green", seed=0)
"""

from __future__ import annotations

from actors.policies.base import Policy
from actors.policies.experts import EXPERTS, ClothExpert, LiftExpert, ReachExpert, StackExpert
from actors.policies.mistakes import Mistakes, mistakes_from, parse_mistakes
from actors.policies.random_watcher import RandomWatcher

POLICY_NAMES = ("random_watcher", "expert")
AGENT_PREFIX = "agent:"
"""`agent:<name>` runs the learner's policy <name>, received over the bus (actors.policies.agent)."""
ONLINE_PREFIX = "online:"
"""`online:<name>` runs the online learner's SAC / DDPG actor <name>, exploring (actors.policies.online)."""
INTERVENE_PREFIX = "intervene:"
"""`intervene:<name>`: `agent:<name>` drives, the task's scripted expert takes over when it goes wrong and
hands back (actors.policies.intervener, the simulated intervener)."""
BUS_PREFIXES = (AGENT_PREFIX, ONLINE_PREFIX, INTERVENE_PREFIX)
FILE_PREFIX = "file:"
"""`file:<path>`: a D4PG policy file (safetensors as the learner exports it), validated, run without a bus."""


def bus_policy(spec: str, session, keys, exploration_noise: float = 0.0, *, env=None, task: str | None = None,
               mistakes: Mistakes | None = None, rules=None) -> Policy:
    """The policy that `agent:<name>`, `online:<name>` or `intervene:<name>` names, following <name>'s weights
    on the bus.

    exploration_noise > 0 (agent: and intervene: only): Gaussian noise of that sigma on the agent's actions.
    intervene: needs the cage `env` (for its progress) and the `task` whose expert (erring as `mistakes`
    say; default the "paper" profile) takes over by `rules` (an `InterventionRules`; None: its defaults)."""
    prefix, _, name = spec.partition(":")
    if prefix + ":" == INTERVENE_PREFIX:
        from actors.policies.intervener import SimulatedIntervener

        if env is None or task is None:
            raise ValueError("intervene:<name> needs the cage env and the task")
        cage = env.unwrapped
        agent = bus_policy(AGENT_PREFIX + name, session, keys, exploration_noise, env=env)
        return SimulatedIntervener(agent, lambda seed: make_policy("expert", task, seed, mistakes),
                                   progress=lambda: cage.task.progress(cage.state()), rules=rules)
    if prefix + ":" == ONLINE_PREFIX:
        from actors.policies.online import OnlinePolicy  # torch: only for learned policies

        if exploration_noise:
            raise ValueError("online:<name> actors explore as their learner's method does; "
                             "exploration noise is for agent:<name>")
        return OnlinePolicy(name, session, keys, env_spec=_env_spec(env))
    if prefix + ":" == AGENT_PREFIX:
        from actors.policies.agent import AgentPolicy

        return AgentPolicy(name, session, keys, exploration_noise=exploration_noise, env_spec=_env_spec(env))
    raise ValueError(f"not a bus policy: {spec!r}; expected one of {BUS_PREFIXES} + <name>")


def _env_spec(env):
    """What received networks must fit (None without an env: not checked)."""
    from actors.policies.agent import EnvSpec

    return None if env is None else EnvSpec.of(env)


def make_policy(name: str, task: str, seed: int = 0, mistakes: Mistakes | None = None, env=None) -> Policy:
    """A policy by name for `task`; "expert" is the task's scripted expert; `mistakes` how it errs
    (actors.policies.mistakes; default the "paper" profile); `file:<path>` a policy file (WeightsError or
    OSError if it cannot be read, is not one, or does not fit `env` when given)."""
    if name.startswith(FILE_PREFIX):
        from actors.policies.agent import AgentPolicy  # torch: only for learned policies

        if mistakes is not None:
            raise ValueError("mistakes are for the scripted policies, not a policy file")
        return AgentPolicy.from_file(name[len(FILE_PREFIX):], env_spec=_env_spec(env))
    if name == "random_watcher":
        return RandomWatcher(seed=seed, mistakes=mistakes)
    if name == "expert":
        if task not in EXPERTS:
            raise ValueError(f"no expert for task {task!r}; experts exist for {tuple(EXPERTS)}")
        return EXPERTS[task](seed=seed, mistakes=mistakes)
    raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")


__all__ = [
    "AGENT_PREFIX", "BUS_PREFIXES", "EXPERTS", "FILE_PREFIX", "INTERVENE_PREFIX", "ONLINE_PREFIX", "bus_policy", "POLICY_NAMES", "ClothExpert", "LiftExpert",
    "Mistakes", "Policy", "RandomWatcher", "ReachExpert", "StackExpert", "make_policy", "mistakes_from", "parse_mistakes",
]
