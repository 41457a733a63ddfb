"""Configuration of the online learners from demonstrations: SAC / DDPG with R2 and STIR2.

One frozen dataclass holds every constant of `papers/sacr2.txt` and chapters 4-5 of
`papers/thesis-rl-from-demonstrations.txt`; every component is a switch, so each method of the
thesis's Table 5.1 (and its DDPG counterpart) is a config:

    config = method_config("sac-stir2")           # SAC + R2 + n-step + Q-filtered BC + SAIL
    config = method_config("ddpg-r2", seed=3)
    config = dataclasses.replace(method_config("sac-demo"), num_initial_demos=0)   # no demonstrations

Constants marked (paper) come from the papers; the others are the usual SAC / DDPG choices (the
papers give none), marked (ours).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass

from learner.pve.config import CAMERAS

TASKS = ("reach", "push_button", "slide", "lift_green")
"""Cage tasks the online learners run (their sparse-reward forms: learner.online.cage)."""
ALGORITHMS = ("sac", "ddpg")
DEMO_BUFFERS = ("shared", "separate")
DEFAULT_PIXEL_CAMERAS = ("front_left", "wrist")
"""The end-to-end pixel agent's cameras unless told: the vision encoder's (`EncoderConfig().cameras`)."""
PIXEL_FIELDS = ("pixels", "pixel_cameras", "pixel_image_size", "pixel_channels", "pixel_feature_dim")
OPTIONAL_FIELDS = {"bc_reduction": "mean", "time_limit_terminal": False}
"""Fields written by `to_json_dict` only when they differ from these defaults, so that configs (and checkpoints'
identities) made before the field existed read exactly as before."""
MAX_PIXEL_REPLAY_BYTES = 32 * 2**30
"""The most the pixel replay's frames may take (allocated at the start, filled as transitions arrive)."""
PIXEL_REPLAY_CAPACITY = 100_000
"""`flywheel online run --pixels`'s replay capacity unless set: the thesis's budgets (20k-30k env steps + the
demonstrations) never wrap it, and its frames take 4.9 GB at the defaults against 49 GB at the state agent's 1M."""


@dataclass(frozen=True)
class OnlineConfig:
    """Everything that defines one online run from demonstrations."""

    algorithm: str = "sac"
    """"sac" (twin critics, tuned entropy temperature) or "ddpg" (deterministic actor, one critic)."""
    seed: int = 0
    """Seeds the networks, the sampling, the exploration and the environment's episode seeds."""

    # --- data (paper: Sec. 5.5.1 of the thesis, Sec. 5 of sacr2) ---
    num_initial_demos: int = 200
    """Demonstrations in the buffer before training (paper). 0 runs the no-demonstrations experiment."""
    demo_fraction: float = 0.1
    """Share of demonstration transitions kept in the buffer by adding new demonstrations as the agent's
    data grows (paper: 10%); with `demo_buffer="separate"` also the share of every batch."""
    demo_buffer: str = "shared"
    """"shared": one prioritised buffer holding both (paper, all methods but BC); "separate": a demo
    buffer sampled at the fixed `demo_fraction` of each batch (paper, SAC-BC)."""
    demos_successful_only: bool = True
    """Keep only the scripted experts' successful episodes as demonstrations (the papers' planner demos
    all succeed; ours fail ~23% of the time on reach)."""
    random_interactions: int = 1000
    """Uniformly random actions put in the buffer before training, as negative examples (paper)."""
    pretrain_updates: int = 3000
    """Updates on the initial buffer before collecting any episode (paper)."""
    batch_size: int = 64
    """Transitions per update (paper)."""
    replay_ratio: float = 32.0
    """Sampled transitions per collected transition: batch 64 / ratio 32 = 2 env steps per update (paper)."""
    replay_capacity: int = 1_000_000
    """Transitions per buffer (ours)."""
    reset_to_demo_fraction: float = 0.0
    """Share of episodes started from a demonstration's state (same goal, a state of the demo) (SAC-BC: 0.1)."""

    # --- prioritised replay (Schaul et al. 2016, proportional; priority as in sacr2 Sec. 6) ---
    prioritized: bool = True
    """Proportional PER with importance-sampling weights (paper); False samples uniformly."""
    priority_exponent: float = 0.6
    """alpha: P(i) = p_i^alpha / sum_k p_k^alpha (Schaul et al.)."""
    priority_eps: float = 1e-3
    """epsilon of p_i = delta_i^2 + epsilon, given to every transition."""
    demo_priority_bonus: float = 0.0
    """epsilon_D added to demonstrations' priorities (SAC-fD's boost; 0 otherwise)."""
    is_exponent_start: float = 0.4
    """beta of the IS weights (N P(i))^-beta at the first update, annealed linearly to 1 (Schaul et al.)."""
    is_anneal_updates: int = 100_000
    """Updates over which beta reaches 1."""

    # --- R2 (thesis ch. 4) ---
    r2: bool = False
    """Reward relabelling: bonus on the last L non-final transitions of demos and successful episodes."""
    r2_relabel_steps: int = 10
    """L (paper: 10)."""
    r2_bonus: float | None = None
    """b; None: the largest allowed by b * sum_{i<L} gamma^i <= R * gamma^L (paper)."""
    r2_relabel_online: bool = True
    """Relabel the agent's successful episodes too (False: the "no relabelling" ablation, demos only)."""
    r2_scheduled_decay: bool = True
    """b_k = b (1 - zeta_k), zeta the success rate over the last `success_window` episodes (paper)."""
    r2_safety_patience: int = 5000
    """Updates without a new best success rate before the safety decay starts (paper: 5000)."""
    r2_safety_decay_updates: int = 1000
    """Length of the linear safety decay of the bonus to 0 (ours: "quickly")."""
    success_window: int = 100
    """Episodes in the success rate zeta (paper: 100)."""
    success_reward: float = 100.0
    """R, the sparse terminal reward of the task (paper and the cage's reach: +100)."""

    # --- STIR2 losses (thesis ch. 5) ---
    n_step: int = 5
    """n of the n-step critic loss (paper)."""
    n_step_weight: float = 0.0
    """lambda_n: L_critic = L_1 + lambda_n L_n (paper: 1 when on, 0 off)."""
    bc_weight: float = 0.0
    """lambda_BC: L_actor = L + lambda_BC L_BC over the batch's demonstrations (paper: 2 when on)."""
    bc_q_filter: bool = True
    """Keep a demo's BC term only where Q(s, a_demo) > Q(s, pi(s)) (thesis eq. 5.3; sacr2 dropped it)."""
    bc_reduction: str = "mean"
    """How the BC term adds up the batch's demonstrations: "mean" over them (ours, as before) or "sum" (eq. 5.3
    read literally: a sum over the demonstrations, 6-10x stronger at batch 64 with 10% demonstrations)."""
    sail_weight: float = 0.0
    """lambda_SAIL of r~ = r + lambda (max(G_t, Q'(s, a)) - V(s)) (paper: 0.9 when on, 0 off)."""
    time_limit_terminal: bool = False
    """True: an agent episode cut by the time limit (or the cage's safety stop) ends in a terminal, discount 0
    after its last step, as many SAC implementations store it; False (the default, correct for a time limit
    the state does not show): the critic bootstraps there. A variant for the value audit's finding that
    reach's stalled episodes never succeed later (docs/ONLINE.md)."""

    # --- SAC / DDPG (ours: the usual values) ---
    discount: float = 0.99
    """gamma."""
    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden ReLU layers of the actor, each critic and the value network."""
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    """Adam learning rates of the actor, the critics and SAIL's value network (SAC: 3e-4)."""
    temperature_lr: float = 3e-4
    """Adam learning rate of log alpha (SAC)."""
    initial_temperature: float = 1.0
    """alpha at the start (SAC)."""
    target_entropy: float | None = None
    """Entropy target of the temperature loss; None: -action_dim (SAC)."""
    target_smoothing: float = 0.005
    """tau of the Polyak averaging of the target networks."""
    l2_weight: float = 1e-4
    """Weight of the L2 loss on the actor's and critics' weight matrices (paper: L2 on, value ours)."""
    exploration_noise: float = 0.2
    """DDPG: std of the Gaussian noise on actions while collecting."""
    max_grad_norm: float = 40.0
    """Gradient-norm clip per network (ours, as the D4PG learner)."""
    normalise_observations: bool = True
    """Standardise the state features by the mean and std of the initial buffer (demos + random
    interactions), frozen after (ours: positions in metres are ~0.1 in scale, which slows learning)."""
    min_feature_std: float = 0.01
    """Floor of the normaliser's std, so near-constant features are not blown up."""

    # --- observations from pixels: SAC-PVE (thesis ch. 6) ---
    encoder: str | None = None
    """Path of a pre-trained vision encoder (`flywheel encoder train`'s v<n>/ or its encoder.safetensors).
    Set, the agent's input is the frozen encoder's features of `encoder_cameras` followed by the robot's
    proprio (SAC-PVE), the env renders those cameras, and no privileged state reaches the agent; the replay
    holds the features, not the frames. None: the task's privileged state features."""
    encoder_cameras: tuple[str, ...] = ()
    """Cameras whose encoder features the agent reads, in order: some of those the encoder was trained on
    (checked when it is loaded). Empty: all of the encoder's, in its order."""

    # --- end to end from pixels: the thesis's "SAC-Demo (end to end)" baseline (Table 6.1) ---
    pixels: bool = False
    """Train a convolutional encoder of `pixel_cameras` from the critic's loss, the actor reading its features
    detached (`learner.online.pixels`); the input is those features then the robot's proprio, the env renders
    the cameras and the replay holds their uint8 frames at `pixel_image_size`. SAC without SAIL; in one process."""
    pixel_cameras: tuple[str, ...] = ()
    """Cameras the pixel agent sees, in order. Empty: front_left and wrist, the vision encoder's defaults
    (`learner.pve.config.EncoderConfig`), so that the two compare."""
    pixel_image_size: int = 64
    """Every frame is resized to this square, as the vision encoder resizes them (its default: 64)."""
    pixel_channels: tuple[int, ...] = (16, 32, 32)
    """Widths of the encoder's stride-2 3x3 convolutions (ours: sized for a CPU)."""
    pixel_feature_dim: int = 32
    """Features per camera (the vision encoder's default: 32)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")
        if self.demo_buffer not in DEMO_BUFFERS:
            raise ValueError(f"demo_buffer must be one of {DEMO_BUFFERS}, got {self.demo_buffer!r}")
        for name in ("demo_fraction", "reset_to_demo_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        for name in ("batch_size", "replay_capacity", "n_step", "r2_relabel_steps", "success_window",
                     "is_anneal_updates", "r2_safety_decay_updates"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_initial_demos", "random_interactions", "pretrain_updates", "r2_safety_patience"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("replay_ratio", "actor_lr", "critic_lr", "value_lr", "temperature_lr",
                     "initial_temperature", "max_grad_norm", "priority_eps", "success_reward"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        for name in ("n_step_weight", "bc_weight", "sail_weight", "l2_weight", "exploration_noise",
                     "demo_priority_bonus", "priority_exponent"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0 and finite, got {value}")
        if not 0.0 <= self.is_exponent_start <= 1.0:
            raise ValueError(f"is_exponent_start must be in [0, 1], got {self.is_exponent_start}")
        if not 0.0 < self.target_smoothing <= 1.0:
            raise ValueError(f"target_smoothing must be in (0, 1], got {self.target_smoothing}")
        if self.bc_reduction not in ("mean", "sum"):
            raise ValueError(f"bc_reduction must be 'mean' or 'sum', got {self.bc_reduction!r}")
        if self.r2_bonus is not None and not (math.isfinite(self.r2_bonus) and self.r2_bonus >= 0):
            raise ValueError(f"r2_bonus must be None or >= 0, got {self.r2_bonus}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError("hidden_dims must be positive and non-empty")
        if self.encoder is not None and (not isinstance(self.encoder, str) or not self.encoder.strip()):
            raise ValueError(f"encoder must be None or the path of an encoder, got {self.encoder!r}")
        if isinstance(self.encoder_cameras, str) or not isinstance(self.encoder_cameras, (list, tuple)):
            raise ValueError(f"encoder_cameras must be a list of camera names, got {self.encoder_cameras!r}")
        object.__setattr__(self, "encoder_cameras", tuple(self.encoder_cameras))
        cameras = self.encoder_cameras
        if len(set(cameras)) != len(cameras) or not set(cameras) <= set(CAMERAS):
            raise ValueError(f"encoder_cameras must be distinct ones of {CAMERAS}, got {list(cameras)}")
        if cameras and self.encoder is None:
            raise ValueError("encoder_cameras needs an encoder (they choose which of its cameras the agent reads)")
        self._check_pixels()

    def _check_pixels(self) -> None:
        for name in ("pixel_cameras", "pixel_channels"):
            if isinstance(getattr(self, name), str) or not isinstance(getattr(self, name), (list, tuple)):
                raise ValueError(f"{name} must be a list, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(getattr(self, name)))
        cameras = self.pixel_cameras
        if len(set(cameras)) != len(cameras) or not set(cameras) <= set(CAMERAS):
            raise ValueError(f"pixel_cameras must be distinct ones of {CAMERAS}, got {list(cameras)}")
        for name in ("pixel_image_size", "pixel_feature_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= 1024:
                raise ValueError(f"{name} must be an integer in [1, 1024], got {value!r}")
        channels = self.pixel_channels
        if not channels or len(channels) > 6 or not all(isinstance(c, int) and not isinstance(c, bool) and 1 <= c <= 512
                                                        for c in channels):
            raise ValueError(f"pixel_channels must be 1 to 6 widths in [1, 512], got {list(channels)}")
        if self.pixel_image_size % 2 ** len(channels):
            raise ValueError(f"pixel_image_size {self.pixel_image_size} must be a multiple of 2^{len(channels)} (one "
                             f"halving per stride-2 convolution of pixel_channels {list(channels)})")
        if not self.pixels:
            if cameras:
                raise ValueError("pixel_cameras needs pixels (they choose the cameras the end-to-end encoder sees)")
            return
        if self.encoder is not None:
            raise ValueError("pixels trains its own encoder end to end, encoder reads a frozen one: not both")
        if self.algorithm != "sac":
            raise ValueError("pixels: the end-to-end pixel agent is SAC's (DDPG on pixels is not built)")
        if self.sail_weight > 0:
            raise ValueError("pixels: SAIL's value network is not built on pixels (sac-sail, sac-stir2): use sac-demo, sac-fd, "
                             "sac-bc or sac-r2")
        buffers = 2 if self.demo_buffer == "separate" else 1
        frames_bytes = buffers * self.replay_capacity * 2 * self.pixel_frame_bytes  # s and s' held apart
        if frames_bytes > MAX_PIXEL_REPLAY_BYTES:
            raise ValueError(f"pixels: {buffers} replay(s) of {self.replay_capacity} transitions would hold "
                             f"{frames_bytes / 1e9:.1f} GB of frames ({2 * self.pixel_frame_bytes} bytes each); at most "
                             f"{MAX_PIXEL_REPLAY_BYTES / 2**30:.0f} GiB: set replay_capacity lower")

    @property
    def pixel_camera_names(self) -> tuple[str, ...]:
        """The cameras the end-to-end pixel agent sees (`pixel_cameras`, or the vision encoder's default two)."""
        return self.pixel_cameras or DEFAULT_PIXEL_CAMERAS

    @property
    def pixel_frame_bytes(self) -> int:
        """Bytes of one observation's frames in the pixel replay: uint8 (K, 3, S, S)."""
        return len(self.pixel_camera_names) * 3 * self.pixel_image_size ** 2

    @property
    def env_steps_per_update(self) -> float:
        """Collected transitions per update: batch_size / replay_ratio (paper: 64 / 32 = 2)."""
        return self.batch_size / self.replay_ratio

    def to_json_dict(self) -> dict:
        """Every field; the pixel agent's only when `pixels` is on, so a state or SAC-PVE config reads exactly as
        before they existed (its checkpoints' identity too)."""
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        d = {k: v for k, v in d.items() if OPTIONAL_FIELDS.get(k, object()) != v}
        return d if self.pixels else {k: v for k, v in d.items() if k not in PIXEL_FIELDS}


# The components of each method (thesis Sec. 5.3.1 and 5.5.1). STIR2 = R2 + n-step + BC + SAIL.
_COMPONENTS: dict[str, dict] = {
    "demo": {},
    "fd": {"n_step_weight": 1.0, "demo_priority_bonus": 1.0},
    "bc": {"bc_weight": 2.0, "demo_buffer": "separate", "reset_to_demo_fraction": 0.1},
    "sail": {"sail_weight": 0.9},
    "r2": {"r2": True},
    "stir2": {"r2": True, "n_step_weight": 1.0, "bc_weight": 2.0, "sail_weight": 0.9},
}
METHODS = tuple(f"{algo}-{name}" for algo in ALGORITHMS for name in _COMPONENTS)
"""sac-demo, sac-fd, sac-bc, sac-sail, sac-r2, sac-stir2 and the ddpg-* counterparts."""


def method_config(method: str, **overrides) -> OnlineConfig:
    """The config of a named method of Table 5.1 ("sac-stir2", "ddpg-bc", ...), with `overrides`."""
    algo, _, name = method.lower().partition("-")
    if algo not in ALGORITHMS or name not in _COMPONENTS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    return OnlineConfig(**{"algorithm": algo, **_COMPONENTS[name], **overrides})


def config_override(text: str) -> tuple[str, object]:
    """`name=value` for an `OnlineConfig` field, the value parsed as JSON (bare words as strings)."""
    name, sep, raw = text.partition("=")
    if not sep or name not in {f.name for f in dataclasses.fields(OnlineConfig)}:
        raise argparse.ArgumentTypeError(f"{text!r}: expected <OnlineConfig field>=<value>")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return name, tuple(value) if isinstance(value, list) else value
