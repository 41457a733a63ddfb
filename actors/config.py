"""Configuration of one actor process."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from actors.policies.intervener import InterventionRules
from actors.policies.mistakes import Mistakes
from wire.bus import BusConfig
from wire.messages import EpisodeType, check_identifier

ALL_CAMERAS = ("front_left", "back_left", "wrist")


@dataclass(frozen=True)
class ActorConfig:
    bus: BusConfig
    """How to reach the bus (storage listens; actors usually connect)."""
    actor_id: str = "actor-0"
    """Unique per actor process: names its keys and its spool folder."""
    task: str = "lift_green"
    """Cage task the actor runs; with `env`, the task name its episodes are recorded under."""
    policy: str = "random_watcher"
    """Policy name (see actors.policies.POLICY_NAMES), `module:callable` or an installed policy's name
    (actors.plugins)."""
    env: str | None = None
    """None: the cage. Else any Gymnasium env: a registered id or `module:callable` (actors.plugins)."""
    env_kwargs: dict = field(default_factory=dict)
    """Keyword arguments of `env`'s constructor (gymnasium.make or the callable)."""
    control_period_s: float | None = None
    """Seconds between actions as recorded; None: the env's own (actors.runner.control_period_of)."""
    exploration_noise: float = 0.0
    """agent:<name> and intervene:<name>: sigma of the Gaussian noise added to the agent's actions (0: none)."""
    mistakes: Mistakes | None = None
    """Scripted policies, and the expert of intervene:<name>: how they err (actors.policies.mistakes); None:
    the "paper" profile."""
    intervention_rules: InterventionRules | None = None
    """intervene:<name>: when the simulated intervener takes over and for how long; None: its defaults."""
    episodes: int | None = None
    """Episodes to produce; None runs until stopped."""
    seed: int = 0
    """Seed of the first episode; episode i uses seed + i."""
    cameras: tuple[str, ...] = ALL_CAMERAS
    """Cameras rendered and sent; () for state only."""
    labels: bool = False
    """Each camera also sends its depth and segmentation streams (actors.cage.labels)."""
    condition: str = "train"
    """"train", or an evaluation set whose 10 conditions are cycled."""
    episode_type: str | None = None
    """Override the episode type the policy implies (e.g. "evaluation" for `flywheel eval`)."""
    spool_dir: Path = Path("data/spool")
    """Unacknowledged episodes live in <spool_dir>/<actor_id>/."""
    record_dir: Path | None = None
    """Also write each produced episode as <record_dir>/<episode_id>.mcap (a local copy)."""
    batch_steps: int = 10
    """Time steps per StepBatch message (10 = one per second of robot time)."""
    resend_after_s: float = 30.0
    """Resend an episode storage has not acknowledged after this long."""
    drain_timeout_s: float = 60.0
    """After the last episode, wait this long for acknowledgements before exiting."""
    stop_drain_timeout_s: float = 3.0
    """On a stop request, wait only this long (the spool keeps the rest for the next run)."""

    def __post_init__(self) -> None:
        check_identifier("actor_id", self.actor_id)
        check_identifier("task", self.task)
        if self.env is not None:
            self._check_plugin_env()
        elif self.env_kwargs or self.control_period_s is not None:
            raise ValueError("env_kwargs and control_period_s are for a Gymnasium env (--env); the cage has its own")
        if self.control_period_s is not None and not 0 < self.control_period_s <= 3600:
            raise ValueError(f"control_period_s must be in (0, 3600] seconds, got {self.control_period_s}")
        if self.episodes is not None and self.episodes < 0:
            raise ValueError("episodes must be >= 0 or None (forever)")
        if not 0.0 <= self.exploration_noise <= 1.0:
            raise ValueError("exploration_noise must be in [0, 1]")
        if self.exploration_noise and not self.policy.startswith(("agent:", "intervene:")):
            raise ValueError(f"exploration_noise is for agent:<name> and intervene:<name> policies, not {self.policy!r}")
        if self.mistakes is not None and self.policy not in ("expert", "random_watcher") \
                and not self.policy.startswith("intervene:"):
            raise ValueError(f"mistakes are for the scripted policies (expert, random_watcher) and the expert of "
                             f"intervene:<name>, not {self.policy!r}")
        if self.intervention_rules is not None and not self.policy.startswith("intervene:"):
            raise ValueError(f"intervention rules are for intervene:<name> policies, not {self.policy!r}")
        if not 1 <= self.batch_steps <= 1000:
            raise ValueError("batch_steps must be in [1, 1000]")
        unknown = set(self.cameras) - set(ALL_CAMERAS)
        if unknown:
            raise ValueError(f"unknown cameras {sorted(unknown)}")
        for name in ("resend_after_s", "drain_timeout_s", "stop_drain_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        object.__setattr__(self, "spool_dir", Path(self.spool_dir))
        if self.episode_type is not None:
            object.__setattr__(self, "episode_type", EpisodeType(self.episode_type))

    def _check_plugin_env(self) -> None:
        """What the cage alone has: scripted policies and their intervener, eval sets, mistakes, labels."""
        cage_only = ("random_watcher", "expert", "intervene:")
        if self.policy.startswith(cage_only):
            raise ValueError(f"policy {self.policy!r} runs in the cage only; with a Gymnasium env use "
                             "online:<name>, agent:<name>, file:<path> or your own policy (module:callable or an "
                             "installed name)")
        if self.mistakes is not None or self.labels:
            raise ValueError("mistakes and labels are the cage's; a Gymnasium env has neither")
        if not isinstance(self.env_kwargs, dict):
            raise ValueError("env_kwargs must be a dict of keyword arguments")
