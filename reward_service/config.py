"""Configuration of the reward service."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from learner.d4pg.config import VARIANTS  # the agent's two variants: state features, or cameras
from wire.bus import BusConfig
from wire.messages import check_identifier


@dataclass(frozen=True)
class RewardServiceConfig:
    bus: BusConfig
    """How to reach storage's NES queryables."""
    tasks: tuple[str, ...] = ("lift_green", "stack_green_on_red")
    """Tasks to learn reward models for."""
    model_dir: Path = Path("data/reward_models")
    """Weights go to <model_dir>/<task>/v<version>/."""
    variant: str = "state"
    """"state" (proprio + privileged; fast on CPU) or "pixel" (cameras + proprio)."""
    encoder: Path | None = None
    """Pixel variant: a pre-trained vision encoder (`flywheel encoder train`'s v<n>/ or its encoder.safetensors)
    whose frozen features of the cameras the models read, a small head trained on them and the proprio
    (`reward_service.vision`). None: the paper's pixel network, trained whole."""
    min_sketches: int = 20
    """Train a task's first model once it has this many sketches."""
    retrain_every: int = 50
    """Train a new version once this many sketches arrived after the latest one."""
    train_steps: int = 4000
    """Gradient steps per training."""
    mu_s: float = 0.02
    """Sketch margin of L_rank: pairs sketched further apart than this must be ordered. The paper's 0.2
    leaves a lift's approach and a random watcher's whole episode unordered; 0.02 was chosen by the
    held-out metrics (docs/REWARD.md, "The margins")."""
    mu_r: float = 0.01
    """Reward margin of L_rank: by at least this much (the paper: 0.1)."""
    annotate_batch: int = 32
    """Episodes annotated per round and task (a round also checks for training)."""
    poll_interval_s: float = 2.0
    """Wait between rounds that found nothing to do."""
    nes_timeout_s: float = 30.0
    """Timeout of each NES request."""
    seed: int = 0
    service_id: str = "reward-0"

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "model_dir", Path(self.model_dir))
        if self.encoder is not None:
            object.__setattr__(self, "encoder", Path(self.encoder))
        for task in self.tasks:
            check_identifier("task", task)
        check_identifier("service_id", self.service_id)
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.encoder is not None and self.variant != "pixel":
            raise ValueError(f"an encoder reads cameras: the {self.variant} variant reads none (--variant pixel does)")
        if min(self.min_sketches, self.retrain_every, self.train_steps, self.annotate_batch) < 1:
            raise ValueError("min_sketches, retrain_every, train_steps and annotate_batch must be >= 1")
        if not (0 <= self.mu_s <= 1 and 0 <= self.mu_r <= 1):
            raise ValueError(f"mu_s and mu_r must lie in [0, 1], got {self.mu_s}, {self.mu_r}")
        if self.poll_interval_s <= 0 or self.nes_timeout_s <= 0:
            raise ValueError("poll_interval_s and nes_timeout_s must be positive")
