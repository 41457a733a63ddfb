"""Configuration of the batch-RL agent (Sec. II-E and III of the sketching paper).

One frozen dataclass that rebuilds the networks, the losses and the optimisers; it is saved as JSON in
every checkpoint so that a checkpoint alone is enough to resume.

    config = AgentConfig(variant="state", recurrent=True, distributional=True)
    learner = D4PGLearner(config)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

VARIANTS = ("state", "pixel")
"""Observation variants: proprio + privileged object state (fast on CPU), or cameras + proprio."""

CAMERA_NAMES = ("front_left", "back_left", "wrist")
"""Cameras of the cage (the pixel variant reads a subset)."""

CRITIC_LOSSES = ("huber", "mse")

STATE_INPUTS = ("raw", "relative")
"""How the state variant builds its input vector from proprio and privileged (`learner.d4pg.networks.state_vector`)."""

PINCH_POS = slice(0, 3)
"""The pinch point's world position within proprio (actors.cage.env.PROPRIO_LAYOUT["pinch_pos"])."""
WRIST_WRENCH = slice(18, 24)
"""Wrist force and torque within proprio (PROPRIO_LAYOUT "wrist_force", "wrist_torque")."""
OBJECT_POSITIONS = (slice(0, 3), slice(13, 16), slice(26, 29))
"""Red, green and blue object positions within privileged (PRIVILEGED_LAYOUT "<object>_pos")."""


def check_camera_encoder(cameras: tuple[str, ...], resnet_channels: tuple[int, ...]) -> None:
    """The settings of `learner.encoders.CameraEncoder` every pixel network shares; ValueError if wrong."""
    if not cameras or len(set(cameras)) != len(cameras):
        raise ValueError(f"the pixel variant needs distinct cameras, got {cameras}")
    unknown = set(cameras) - set(CAMERA_NAMES)
    if unknown:
        raise ValueError(f"unknown cameras {sorted(unknown)}; the cage has {CAMERA_NAMES}")
    if not resnet_channels or min(resnet_channels) < 1:
        raise ValueError("resnet_channels must be positive and non-empty")
"""TD losses of the non-distributional (scalar) critic ablation."""


@dataclass(frozen=True)
class AgentConfig:
    """Everything needed to rebuild a D4PG-like learner."""

    variant: str = "state"
    """"state" (proprio + privileged, MLP embedding) or "pixel" (cameras + proprio, ResNet + keypoints)."""
    recurrent: bool = True
    """Actor and critic with two layer-normalised LSTMs (paper); False: a feed-forward core of the same width."""
    distributional: bool = True
    """Categorical critic (paper); False: the scalar-critic ablation of Table II."""
    num_atoms: int = 51
    """Atoms K of the categorical value support (C51 / D4PG)."""
    v_min: float = 0.0
    """Lowest atom; sketched rewards lie in [0, 1], so returns lie in [0, 1 / (1 - discount)]."""
    v_max: float = 100.0
    """Highest atom (1 / (1 - 0.99) = 100)."""
    discount: float = 0.99
    """Per-step discount gamma, multiplied by the dm_env per-step discount (0 at a true terminal)."""
    n_step: int = 5
    """Steps n of the n-step return before bootstrapping from the target networks."""
    actor_lr: float = 1e-4
    """Adam learning rate of the policy (1e-4: also Acme's D4PG default)."""
    critic_lr: float = 1e-4
    """Adam learning rate of the critic (1e-4: also Acme's D4PG default)."""
    target_update_period: int = 100
    """Learner steps between copies of the online weights into the target networks."""
    max_grad_norm: float = 40.0
    """Gradient-norm clip of each network (the norm before clipping is reported)."""
    batch_size: int = 64
    """Sequences per batch (the sampler's contract; the learner accepts any batch size)."""
    sequence_length: int = 40
    """Steps T per sampled sequence; must exceed n_step so that at least one target exists."""
    critic_loss: str = "huber"
    """TD loss of the scalar critic: "huber" (delta 1) or "mse"; unused by the distributional critic."""
    action_dim: int = 7
    """Action width: 6 Cartesian velocities + gripper, each in [-1, 1]."""
    proprio_dim: int = 24
    """Length of the "proprio" observation."""
    privileged_dim: int = 60
    """Length of the "privileged" observation (state variant only)."""
    cameras: tuple[str, ...] = ("front_left", "wrist")
    """Cameras the pixel variant encodes (the paper's lift_green / stack agents use front-left and wrist)."""
    embed_dim: int = 128
    """Width of the linear -> layer norm -> tanh embedding of the vector observations."""
    torso_dim: int = 256
    """Width of the linear (+ ReLU) layers between the features and the core."""
    core_dim: int = 256
    """Hidden units of each of the two LSTMs (or of the two feed-forward core layers)."""
    resnet_channels: tuple[int, ...] = (16, 32)
    """Channels of the per-camera ResNet stages; each stage halves the resolution (pixel variant)."""
    keypoints: int = 64
    """Spatial-softmax channels per camera; each gives one (x, y) keypoint."""
    logit_noise: float = 0.1
    """Half width of the U[-noise, noise] noise added to the keypoint logits in training mode."""
    normalise_inputs: bool = False
    """State variant: standardise [proprio, privileged] by a mean and std held as weights (set from the
    data before training, `learner.d4pg.learning.set_input_normalisation`); False: raw inputs, no such tensors."""
    bc_alpha: float = 0.0
    """0: the paper's DPG actor. > 0: TD3+BC's actor loss with this alpha (2.5 in TD3+BC), an offline
    regulariser outside the paper's method (learner.d4pg.losses.bc_regularised_actor_loss)."""
    state_inputs: str = "raw"
    """State variant: "raw" = [proprio, privileged] (84 values); "relative" = proprio without the wrist
    force/torque (heavy-tailed actuator noise, 4-45 N std), privileged, and each object's position minus
    the pinch point's (18 + 60 + 9 = 87 values): what the policy must reach is then one vector away."""
    bc_q_filter: bool = False
    """With bc_alpha > 0: clone only the data's actions whose Q beats the policy's (learner.d4pg.losses.q_filter_weights)."""
    bc_return_filter: bool = False
    """With bc_alpha > 0: clone only the data's actions whose observed n-step return beats the target
    networks' value of the state, 1[sum_k gamma^k r_{t+k} + gamma^n V'(x_{t+n}) > V'(x_t)] with
    V'(x) = Q'(x, pi'(x)) (learner.d4pg.losses.return_filter_weights). Unlike bc_q_filter it judges the
    action by what followed it in the data, not by the critic's Q of it (CRR's binary filter with a
    one-sample advantage)."""
    bc_task_rows: bool = False
    """With bc_alpha > 0: the clone term averages over the batch's task rows only (the first
    `task_rows` rows, drawn from the target task's subset), while the critic and the DPG term still
    learn from every row: clone the task's data, evaluate actions on all of it. False: clone every row."""
    cql_alpha: float = 0.0
    """0: the paper's critic. > 0: adds cql_alpha * CQL(H)'s penalty (learner.d4pg.losses.conservative_penalty),
    in units of the value support's width v_max - v_min, to the critic loss: an offline regulariser
    against over-estimating actions the data never took, outside the paper's method."""
    cql_actions: int = 4
    """Uniform random actions per state in the CQL penalty (plus the policy's action)."""
    cql_temperature: float = 1.0
    """Temperature tau of the CQL penalty's logsumexp, in return units."""
    held_actions: tuple[int, ...] = ()
    """Action indices the policy always outputs as 0, e.g. (3, 4) (roll and pitch rates) when the training
    data never varies them beyond noise, so that the critic cannot rank them (docs/LEARNER.md, Results)."""
    dqda_clip: float = 0.0
    """0: the paper's DPG actor. > 0: dQ/da is clipped elementwise to [-dqda_clip, dqda_clip] before it
    flows into the policy (Acme D4PG's `dqda_clipping`; learner.d4pg.losses.clipped_dqda): one action
    the critic rates steeply cannot dominate the policy's step."""
    layer_norm_torso: bool = False
    """False: the paper's torsos, linear -> ReLU. True: the actor's and the critic's torso layer is
    linear -> layer norm -> tanh (Acme D4PG's `LayerNormMLP` first layer), bounding what reaches the core."""
    policy_head_init_scale: float = 0.0
    """0: PyTorch's default initialisation of the policy's last linear layer. > 0: its weights drawn
    from U(-s, s) and its bias 0, so that the first actions are near 0 (Acme D4PG's near-zero policy
    head): |a_i| <= s * sum_j |x_j| of the core's output x."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not isinstance(self.resnet_channels, (list, tuple)) or len(self.resnet_channels) > 8:
            raise ValueError(f"resnet_channels must be at most 8 stages, got {self.resnet_channels!r}"[:200])
        object.__setattr__(self, "resnet_channels", tuple(int(c) for c in self.resnet_channels))
        object.__setattr__(self, "held_actions", tuple(self.held_actions))
        if any(isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < self.action_dim for i in self.held_actions) \
                or len(set(self.held_actions)) != len(self.held_actions):
            raise ValueError(f"held_actions must be distinct indices in [0, {self.action_dim}), got {self.held_actions}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.state_inputs not in STATE_INPUTS:
            raise ValueError(f"state_inputs must be one of {STATE_INPUTS}, got {self.state_inputs!r}")
        if self.critic_loss not in CRITIC_LOSSES:
            raise ValueError(f"critic_loss must be one of {CRITIC_LOSSES}, got {self.critic_loss!r}")
        if self.variant == "pixel":
            check_camera_encoder(self.cameras, self.resnet_channels)
        if self.num_atoms < 2:
            raise ValueError(f"num_atoms must be >= 2, got {self.num_atoms}")
        if not (math.isfinite(self.v_min) and math.isfinite(self.v_max) and self.v_min < self.v_max):
            raise ValueError(f"need finite v_min < v_max, got [{self.v_min}, {self.v_max}]")
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must be in [0, 1], got {self.discount}")
        if self.n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {self.n_step}")
        if self.sequence_length <= self.n_step:
            raise ValueError(f"sequence_length ({self.sequence_length}) must exceed n_step ({self.n_step})")
        for name in ("actor_lr", "critic_lr", "max_grad_norm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        for name in ("target_update_period", "batch_size", "action_dim", "proprio_dim", "privileged_dim",
                     "embed_dim", "torso_dim", "core_dim", "keypoints", "num_atoms", "n_step", "sequence_length"):
            value = getattr(self, name)  # whole numbers: a config also arrives from peers, in weights
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not (math.isfinite(self.cql_alpha) and self.cql_alpha >= 0):
            raise ValueError(f"cql_alpha must be finite and >= 0, got {self.cql_alpha}")
        if self.cql_actions < 1 or not (math.isfinite(self.cql_temperature) and self.cql_temperature > 0):
            raise ValueError(f"need cql_actions >= 1 and cql_temperature > 0, got {self.cql_actions}, {self.cql_temperature}")
        if not (math.isfinite(self.bc_alpha) and self.bc_alpha >= 0):
            raise ValueError(f"bc_alpha must be finite and >= 0, got {self.bc_alpha}")
        if self.bc_q_filter and self.bc_return_filter:
            raise ValueError("choose one of bc_q_filter and bc_return_filter")
        if (self.bc_q_filter or self.bc_return_filter) and self.bc_alpha == 0:
            raise ValueError("bc_q_filter and bc_return_filter filter the BC term: they need bc_alpha > 0")
        if self.bc_task_rows and self.bc_alpha == 0:
            raise ValueError("bc_task_rows limits the BC term to the task rows: it needs bc_alpha > 0")
        for name in ("dqda_clip", "policy_head_init_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0 (0: off), got {value!r}")
        if not isinstance(self.layer_norm_torso, bool):
            raise ValueError(f"layer_norm_torso must be true or false, got {self.layer_norm_torso!r}")
        if not 0.0 <= self.logit_noise < 10.0:
            raise ValueError(f"logit_noise must be in [0, 10), got {self.logit_noise}")

    @property
    def state_dim(self) -> int:
        """Length of the state variant's input vector."""
        if self.state_inputs == "relative":
            wrench = WRIST_WRENCH.stop - WRIST_WRENCH.start
            return self.proprio_dim - wrench + self.privileged_dim + 3 * len(OBJECT_POSITIONS)
        return self.proprio_dim + self.privileged_dim

    @property
    def input_keys(self) -> tuple[str, ...]:
        """The observation streams the networks read."""
        if self.variant == "state":
            return ("proprio", "privileged")
        return (*self.cameras, "proprio")

    def to_json_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json_dict(cls, d: Mapping) -> AgentConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown agent config fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
