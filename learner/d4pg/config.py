"""Configuration of the batch-RL agent (Sec. II-E and III of the sketching paper).

One frozen dataclass that rebuilds the networks, the losses and the optimisers; it is saved as JSON in
every checkpoint so that a checkpoint alone is enough to resume.

    config = AgentConfig(variant="state", recurrent=True, distributional=True)
    learner = D4PGLearner(config)
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from learner.pve.config import EncoderConfig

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


STREAM_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
"""What a stream's name may be (`wire.messages.IDENTIFIER_RE`; not imported: configs travel without the wire)."""
MAX_STREAMS = 64
"""Vector streams a config may name (a peer's config is checked before any network is built)."""
MAX_STREAM_WIDTH = 65_536
"""Values one vector stream may hold."""
MAX_ACTION_BOUND = 1e9
"""Largest action bound a config may carry (an env's bounds are finite; this keeps a peer's config sane)."""


def check_vector_streams(streams: object) -> tuple[tuple[str, int], ...]:
    """`streams` as ((name, width), ...): distinct stream names, each width a whole number in
    [1, MAX_STREAM_WIDTH], at most MAX_STREAMS of them; ValueError otherwise (a config also arrives from
    peers, in weights)."""
    if isinstance(streams, (str, bytes)) or not isinstance(streams, (list, tuple)) or len(streams) > MAX_STREAMS:
        raise ValueError(f"streams must be a list of at most {MAX_STREAMS} [name, width] pairs, got {streams!r}"[:200])
    out = []
    for pair in streams:
        if not isinstance(pair, (list, tuple)) or len(pair) != 2 or not isinstance(pair[0], str) \
                or not STREAM_NAME_RE.match(pair[0]):
            raise ValueError(f"streams entries must be [name, width] pairs of a stream name, got {pair!r}"[:200])
        width = pair[1]
        if isinstance(width, bool) or not isinstance(width, int) or not 1 <= width <= MAX_STREAM_WIDTH:
            raise ValueError(f"stream {pair[0]!r}: width must be an integer in [1, {MAX_STREAM_WIDTH}], got {width!r}"[:200])
        out.append((pair[0], int(width)))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"streams must name each stream once, got {names}"[:200])
    return tuple(out)


def check_action_bounds(low: object, high: object, action_dim: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(low, high) as tuples of floats: both empty ([-1, 1], the cage's), or action_dim finite numbers each,
    |v| <= MAX_ACTION_BOUND, low < high; ValueError otherwise."""
    values = []
    for name, bounds in (("action_low", low), ("action_high", high)):
        if not isinstance(bounds, (list, tuple)) or len(bounds) not in (0, action_dim) or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                or abs(v) > MAX_ACTION_BOUND for v in bounds):
            raise ValueError(f"{name} must be empty or {action_dim} finite numbers, got {bounds!r}"[:200])
        values.append(tuple(float(v) for v in bounds))
    if len(values[0]) != len(values[1]):
        raise ValueError("action_low and action_high must be given together")
    if any(lo >= hi for lo, hi in zip(*values)):
        raise ValueError(f"each action_low must be below its action_high, got {values[0]} and {values[1]}"[:200])
    return values[0], values[1]


def vector_streams_of(specs: Iterable) -> tuple[tuple[str, int], ...]:
    """(name, width) of every 1-D stream that is not an image, in the order recorded (`wire.messages.StreamSpec`s,
    as an episode's start declares them): the state input of an env the learner knows nothing else about."""
    from wire.messages import IMAGE_KINDS  # here: the config itself travels without the wire

    return tuple((s.name, int(s.shape[0])) for s in specs if s.kind not in IMAGE_KINDS and len(s.shape) == 1)


def is_cage_layout(vectors: Iterable[tuple[str, int]], proprio_dim: int = 24, privileged_dim: int = 60) -> bool:
    """True if the recorded vector streams hold the cage's proprio[proprio_dim] and privileged[privileged_dim]
    (then a config reads them as it always has: no `streams`)."""
    widths = dict(vectors)
    return widths.get("proprio") == proprio_dim and widths.get("privileged") == privileged_dim


def _is_unit(low, high) -> bool:
    return all(v == -1 for v in low) and all(v == 1 for v in high)


def unit_actions(actions: np.ndarray, low, high) -> np.ndarray:
    """Actions in the env's units (..., A) -> [-1, 1] by the bounds low, high (A,) each; float32, clipped;
    unchanged where the bounds are [-1, 1] (the cage's)."""
    if _is_unit(low, high):
        return actions
    lo, hi = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return np.clip(2.0 * (np.asarray(actions, np.float32) - lo) / (hi - lo) - 1.0, -1.0, 1.0).astype(np.float32)


def to_env_actions(unit: np.ndarray, low, high) -> np.ndarray:
    """The policy's actions in [-1, 1] (..., A) -> [low, high] per dimension, float32; `unit` itself where the
    bounds are [-1, 1] (the cage's)."""
    if _is_unit(low, high):
        return unit
    lo, hi = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return (lo + (np.asarray(unit, np.float32) + 1.0) * 0.5 * (hi - lo)).astype(np.float32)


def check_camera_encoder(cameras: tuple[str, ...], resnet_channels: tuple[int, ...]) -> None:
    """The settings of `learner.encoders.CameraEncoder` every pixel network shares; ValueError if wrong."""
    if not cameras or len(set(cameras)) != len(cameras):
        raise ValueError(f"the pixel variant needs distinct cameras, got {cameras}")
    unknown = set(cameras) - set(CAMERA_NAMES)
    if unknown:
        raise ValueError(f"unknown cameras {sorted(unknown)}; the cage has {CAMERA_NAMES}")
    if not resnet_channels or min(resnet_channels) < 1:
        raise ValueError("resnet_channels must be positive and non-empty")


def check_image_encoder(encoder: EncoderConfig | Mapping | None, sha256: str, variant: str,
                        cameras: tuple[str, ...]) -> EncoderConfig | None:
    """A pixel network's pre-trained vision encoder (SAC-PVE's, read frozen: the D4PG agent's and the reward
    model's `image_encoder` and `image_encoder_sha256`): its config, as given or from the JSON of a config
    (weights' metadata, checkpoints). ValueError: a sha256 without an encoder, not an encoder's config, not the
    pixel `variant`, `cameras` the encoder was not trained on, a sha256 that is not 64 lowercase hex digits."""
    if isinstance(encoder, Mapping):
        encoder = EncoderConfig.from_json_dict(encoder)
    if encoder is None:
        if sha256:
            raise ValueError("image_encoder_sha256 names an image_encoder, and there is none")
        return None
    if not isinstance(encoder, EncoderConfig):
        raise ValueError(f"image_encoder must be an encoder's config, got {type(encoder).__name__}")
    if variant != "pixel":
        raise ValueError("image_encoder reads cameras: it is the pixel variant's")
    foreign = [c for c in cameras if c not in encoder.cameras]
    if foreign:
        raise ValueError(f"the image encoder was trained on {', '.join(encoder.cameras)}, not on {', '.join(foreign)}")
    if not isinstance(sha256, str) or not re.fullmatch(r"[0-9a-f]{64}", sha256):
        raise ValueError(f"image_encoder_sha256 must be 64 lowercase hex digits, got {sha256!r}"[:200])
    return encoder
"""TD losses of the non-distributional (scalar) critic ablation."""


@dataclass(frozen=True)
class AgentConfig:
    """Everything needed to rebuild a D4PG-like learner."""

    variant: str = "state"
    """"state" (proprio + privileged, or the `streams` of another env; MLP embedding) or "pixel" (cameras +
    proprio, ResNet + keypoints; the cage only)."""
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
    """Action width: 6 Cartesian velocities + gripper, each in [-1, 1] (the cage's); another env's, its own."""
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
    streams: tuple[tuple[str, int], ...] = ()
    """State variant of another env (`flywheel actor --env`): the 1-D streams (name, width) whose values,
    concatenated in this order, are the input vector, as the task's stored episodes record them
    (`vector_streams_of`). (): the cage's proprio[proprio_dim] + privileged[privileged_dim]."""
    action_low: tuple[float, ...] = ()
    """The env's lowest value of each action dimension, as its episodes record it. The networks act and learn
    in [-1, 1]; the learner scales stored actions into it (`unit_actions`) and actors scale the policy's tanh
    output back to [action_low, action_high] (`to_env_actions`). (): [-1, 1], the cage's (nothing scaled)."""
    action_high: tuple[float, ...] = ()
    """The env's highest value of each action dimension, as `action_low`."""
    image_encoder: EncoderConfig | None = None
    """Pixel variant: a pre-trained vision encoder (SAC-PVE's, `flywheel encoder train`) reads every camera,
    frozen, instead of the per-camera ResNet + keypoints; its weights are the policy's and the critic's too,
    loaded from its file (`learner.d4pg.vision.with_pretrained_encoder`), so they travel with the policy's.
    None: the paper's encoder, trained with the networks."""
    image_encoder_sha256: str = ""
    """sha256 of that encoder's weights file: which encoder the networks read (records, checkpoints)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        self._check_image_encoder()
        object.__setattr__(self, "streams", check_vector_streams(self.streams))
        if isinstance(self.action_dim, int) and not isinstance(self.action_dim, bool) and self.action_dim >= 1:
            low, high = check_action_bounds(self.action_low, self.action_high, self.action_dim)
            object.__setattr__(self, "action_low", low)
            object.__setattr__(self, "action_high", high)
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
        if self.streams and self.variant != "state":
            raise ValueError("streams are the state variant's input; the pixel variant reads the cage's cameras "
                             "and proprio only")
        if self.streams and self.state_inputs != "raw":
            raise ValueError("state_inputs 'relative' reads the cage's proprio and privileged layouts; "
                             "another env's streams are read raw")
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

    def _check_image_encoder(self) -> None:
        encoder = check_image_encoder(self.image_encoder, self.image_encoder_sha256, self.variant, self.cameras)
        object.__setattr__(self, "image_encoder", encoder)

    @property
    def state_dim(self) -> int:
        """Length of the state variant's input vector."""
        if self.streams:
            return sum(width for _, width in self.streams)
        if self.state_inputs == "relative":
            wrench = WRIST_WRENCH.stop - WRIST_WRENCH.start
            return self.proprio_dim - wrench + self.privileged_dim + 3 * len(OBJECT_POSITIONS)
        return self.proprio_dim + self.privileged_dim

    @property
    def input_keys(self) -> tuple[str, ...]:
        """The observation streams the networks read."""
        if self.variant == "state":
            return tuple(name for name, _ in self.streams) or ("proprio", "privileged")
        return (*self.cameras, "proprio")

    @property
    def vector_widths(self) -> tuple[tuple[str, int], ...]:
        """(stream, width) of every vector stream the networks read, in order: what an env must give."""
        if self.streams:
            return self.streams
        if self.variant == "state":
            return (("proprio", self.proprio_dim), ("privileged", self.privileged_dim))
        return (("proprio", self.proprio_dim),)

    def action_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(low, high) of each action dimension in the env's units; [-1, 1] where the config carries none."""
        if self.action_low:
            return self.action_low, self.action_high
        return (-1.0,) * self.action_dim, (1.0,) * self.action_dim

    def to_json_dict(self) -> dict:
        """The fields as JSON; `streams`, `action_low`, `action_high` and the image encoder's only when set, so
        that a cage config reads exactly as before they existed (and older readers still take it)."""
        d = {k: [list(p) for p in v] if k == "streams" else list(v) if isinstance(v, tuple) else v
             for k, v in asdict(self).items()}
        d["image_encoder"] = self.image_encoder.to_json_dict() if self.image_encoder is not None else None
        for name in ("streams", "action_low", "action_high", "image_encoder", "image_encoder_sha256"):
            if not d[name]:
                del d[name]
        return d

    @classmethod
    def from_json_dict(cls, d: Mapping) -> AgentConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown agent config fields {sorted(unknown)}")
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
        except TypeError as e:  # a value of the wrong kind (a string where a number belongs)
            raise ValueError(f"bad agent config: {e}"[:300]) from None
