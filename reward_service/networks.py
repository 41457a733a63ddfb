"""Reward networks (Sec. III, "Reward network architecture", of the sketching paper).

Pixel variant, as the paper: every camera through its own small residual network and a spatial-softmax
keypoint layer of 64 channels (64 (x, y) keypoints), with U[-0.1, 0.1] noise added to the keypoint
logits in training only "so that the network learns to concentrate its predictions"; proprioception
through linear -> layer norm -> tanh; the joint features through an MLP ending in a sigmoid, because
sketches lie in [0, 1].

Pixel variant on a pre-trained vision encoder (SAC-PVE's, `flywheel encoder train`; `RewardModelConfig.image_encoder`):
that encoder, frozen, reads every camera instead of the per-camera networks, and only the proprio embedding
and the MLP head train. Its weights are part of the model's, so a loaded model annotates with exactly the
encoder it was trained on, and its config names the encoder's file by sha256.

State variant (ours, for fast CPU runs): proprioception and privileged object state concatenated (another
env's: every value of its recorded 1-D streams, `RewardModelConfig.streams`), through linear -> layer
norm -> tanh, an MLP and a sigmoid.

Both standardise their vector inputs with per-feature mean and std buffers that training fits on the
training set (`fit_input_normalization`); the buffers travel with the weights.

    config = RewardModelConfig(variant="state")
    model = build_reward_model(config)
    reward = model({"proprio": p, "privileged": q})          # (B,) in (0, 1)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from reward_service.config import VARIANTS
from learner.d4pg.config import check_camera_encoder, check_image_encoder, check_vector_streams
from learner.encoders import CameraEncoder, vector_embedding
from learner.pve.config import EncoderConfig
from learner.pve.networks import ImageEncoder

IMAGE_FEATURES = "image_features"
"""The observation key under which a model on a frozen encoder takes its cameras' features already computed
(`encode_frames`; float32 (B, cameras x feature_dim)) instead of the frames: training encodes each frame once."""



@dataclass(frozen=True)
class RewardModelConfig:
    """Everything needed to rebuild a reward network (saved as JSON next to its weights)."""

    variant: str = "state"
    """"state" (proprio + privileged, MLP) or "pixel" (cameras + proprio, ResNet + keypoints)."""
    cameras: tuple[str, ...] = ("front_left", "wrist")
    """Cameras the pixel variant encodes (the paper's lift_green/stack reward uses front-left and wrist)."""
    proprio_dim: int = 24
    """Length of the "proprio" vector."""
    privileged_dim: int = 60
    """Length of the "privileged" vector (state variant only)."""
    proprio_features: tuple[int, ...] = ()
    """Indices of the proprio entries the model reads (empty: all of them)."""
    privileged_features: tuple[int, ...] = ()
    """Indices of the privileged entries the state variant reads (empty: all of them)."""
    embed_dim: int = 128
    """Width of the linear -> layer norm -> tanh embedding of the vector inputs."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the MLP head (ReLU)."""
    resnet_channels: tuple[int, ...] = (16, 32)
    """Channels of the per-camera ResNet stages; each stage halves the resolution (pixel variant)."""
    keypoints: int = 64
    """Spatial-softmax channels per camera; each gives one (x, y) keypoint."""
    logit_noise: float = 0.1
    """Half width of the uniform noise added to the keypoint logits in training mode."""
    streams: tuple[tuple[str, int], ...] = ()
    """State variant of another env (`flywheel actor --env`): the 1-D streams (name, width) whose values,
    concatenated in this order, are the vector input, as the task's stored episodes record them
    (`learner.d4pg.config.vector_streams_of`). (): the cage's proprio and privileged (and their features)."""
    image_encoder: EncoderConfig | None = None
    """Pixel variant: a pre-trained vision encoder (SAC-PVE's, `flywheel encoder train`) reads every camera,
    frozen, instead of the per-camera ResNet + keypoints; its features and the proprio embedding feed the
    MLP head, the only part trained. Its weights are the model's too (`reward_service.vision` loads them
    from the encoder's file). None: the paper's networks, trained with the head."""
    image_encoder_sha256: str = ""
    """sha256 of that encoder's weights file: which encoder the model, and so every annotation it makes, reads."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "streams", check_vector_streams(self.streams))
        if self.streams and (self.variant != "state" or self.proprio_features or self.privileged_features):
            raise ValueError("streams are the state variant's whole input: no pixel variant, no proprio_features "
                             "or privileged_features with them")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "resnet_channels", tuple(int(c) for c in self.resnet_channels))
        for name, dim in (("proprio_features", self.proprio_dim), ("privileged_features", self.privileged_dim)):
            indices = tuple(int(i) for i in getattr(self, name))
            object.__setattr__(self, name, indices)
            if len(set(indices)) != len(indices) or any(not 0 <= i < dim for i in indices):
                raise ValueError(f"{name} must be distinct indices in [0, {dim}), got {indices}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.variant == "pixel":
            check_camera_encoder(self.cameras, self.resnet_channels)
        encoder = check_image_encoder(self.image_encoder, self.image_encoder_sha256, self.variant, self.cameras)
        object.__setattr__(self, "image_encoder", encoder)
        for name in ("proprio_dim", "privileged_dim", "embed_dim", "keypoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if min(self.hidden, default=1) < 1:
            raise ValueError(f"hidden widths must be positive, got {self.hidden}")
        if not 0 <= self.logit_noise < 10:
            raise ValueError(f"logit_noise must be in [0, 10), got {self.logit_noise}")

    @property
    def vector_dim(self) -> int:
        """Width of the vector input after feature selection (proprio, plus privileged for the state variant;
        or the sum of the `streams`' widths)."""
        if self.streams:
            return sum(width for _, width in self.streams)
        proprio = len(self.proprio_features) or self.proprio_dim
        if self.variant == "pixel":
            return proprio
        return proprio + (len(self.privileged_features) or self.privileged_dim)

    @property
    def input_keys(self) -> tuple[str, ...]:
        """The observation streams forward() reads."""
        if self.variant == "state":
            return self.vector_keys
        return (*self.cameras, "proprio")

    @property
    def vector_keys(self) -> tuple[str, ...]:
        """The vector streams (standardised together), in order."""
        if self.streams:
            return tuple(name for name, _ in self.streams)
        return ("proprio", "privileged") if self.variant == "state" else ("proprio",)

    @property
    def vector_widths(self) -> tuple[tuple[str, int], ...]:
        """(stream, width) each vector stream must have in an episode the model reads."""
        if self.streams:
            return self.streams
        widths = {"proprio": self.proprio_dim, "privileged": self.privileged_dim}
        return tuple((k, widths[k]) for k in self.vector_keys)

    def to_json_dict(self) -> dict:
        """The fields as JSON; `streams` and the image encoder's only when set, so that a cage model's config
        reads exactly as before they existed."""
        d = asdict(self)
        d = {k: [list(p) for p in v] if k == "streams" else list(v) if isinstance(v, tuple) else v for k, v in d.items()}
        d["image_encoder"] = self.image_encoder.to_json_dict() if self.image_encoder is not None else None
        for name in ("streams", "image_encoder", "image_encoder_sha256"):
            if not d[name]:
                del d[name]
        return d

    @classmethod
    def from_json_dict(cls, d: Mapping) -> RewardModelConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown reward model config fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


class Standardize(nn.Module):
    """(x - mean) / std per feature, with buffers fitted on training data (identity until fitted)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: torch.Tensor) -> None:
        """x: (N, dim). Constant features get std 1 so they stay finite."""
        std = x.std(dim=0)
        self.mean.copy_(x.mean(dim=0))
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def _columns(x: torch.Tensor, indices: tuple[int, ...]) -> torch.Tensor:
    """x[:, indices], or x itself where indices is empty (all features)."""
    return x[:, list(indices)] if indices else x


def mlp_head(in_dim: int, hidden: tuple[int, ...]) -> nn.Sequential:
    """ReLU MLP to one logit (the sigmoid is applied by the model)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, 1))
    return nn.Sequential(*layers)


class StateRewardNet(nn.Module):
    """r(proprio, privileged) in (0, 1): standardise -> linear/LN/tanh -> MLP -> sigmoid."""

    def __init__(self, config: RewardModelConfig) -> None:
        super().__init__()
        self.config = config
        in_dim = config.vector_dim
        self.normalize = Standardize(in_dim)
        self.embed = vector_embedding(in_dim, config.embed_dim)
        self.head = mlp_head(config.embed_dim, config.hidden)

    def vector_input(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        if self.config.streams:
            return torch.cat([obs[name].to(torch.float32) for name, _ in self.config.streams], dim=-1)  # (B, D)
        proprio = _columns(obs["proprio"].to(torch.float32), self.config.proprio_features)
        privileged = _columns(obs["privileged"].to(torch.float32), self.config.privileged_features)
        return torch.cat((proprio, privileged), dim=-1)  # (B, P + Q) after feature selection

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """obs: "proprio" (B, 24) and "privileged" (B, 60) float (or the config's `streams`) -> reward (B,) in (0, 1)."""
        x = self.embed(self.normalize(self.vector_input(obs)))
        return torch.sigmoid(self.head(x).squeeze(-1))


class PixelRewardNet(nn.Module):
    """r(cameras, proprio) in (0, 1): per-camera ResNet + keypoints (or the frozen pre-trained encoder's
    features of every camera), proprio linear/LN/tanh, MLP, sigmoid."""

    def __init__(self, config: RewardModelConfig) -> None:
        super().__init__()
        self.config = config
        self.image_encoder: ImageEncoder | None = None
        if config.image_encoder is not None:  # one frozen encoder for every camera; its weights are loaded
            self.encoders = nn.ModuleDict()
            self.image_encoder = ImageEncoder(config.image_encoder).eval().requires_grad_(False)
            per_camera = config.image_encoder.feature_dim
        else:
            self.encoders = nn.ModuleDict(
                {cam: CameraEncoder(config.resnet_channels, config.keypoints, config.logit_noise) for cam in config.cameras}
            )
            per_camera = 2 * config.keypoints
        self.normalize = Standardize(config.vector_dim)
        self.embed = vector_embedding(config.vector_dim, config.embed_dim)
        joint = per_camera * len(config.cameras) + config.embed_dim
        self.head = mlp_head(joint, config.hidden)

    def train(self, mode: bool = True) -> PixelRewardNet:
        super().train(mode)
        if self.image_encoder is not None:  # frozen: always as it was trained to be used
            self.image_encoder.eval()
        return self

    def vector_input(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return _columns(obs["proprio"].to(torch.float32), self.config.proprio_features)  # (B, P)

    def image_features(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The frozen encoder's features of each camera's uint8 (B, H, W, 3) frames (resized as the encoder was
        trained), concatenated in config order: (B, cameras x feature_dim), without gradients."""
        with torch.no_grad():
            return torch.cat([self.image_encoder.encode(obs[cam]) for cam in self.config.cameras], dim=-1)

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """obs: each camera uint8 (B, H, W, 3) (a model on a frozen encoder: or their features under
        IMAGE_FEATURES), "proprio" (B, 24) float -> reward (B,) in (0, 1)."""
        if self.image_encoder is None:
            images = [self.encoders[cam](obs[cam]) for cam in self.config.cameras]  # each (B, 2K)
        elif IMAGE_FEATURES in obs:
            images = [obs[IMAGE_FEATURES].to(torch.float32)]  # (B, cameras x F), encoded once (`encode_frames`)
        else:
            images = [self.image_features(obs)]
        proprio = self.embed(self.normalize(self.vector_input(obs)))  # (B, embed_dim)
        return torch.sigmoid(self.head(torch.cat((*images, proprio), dim=-1)).squeeze(-1))


RewardNet = StateRewardNet | PixelRewardNet


def build_reward_model(config: RewardModelConfig) -> RewardNet:
    """The reward network `config` describes, with freshly initialised weights."""
    return StateRewardNet(config) if config.variant == "state" else PixelRewardNet(config)


def fit_input_normalization(model: RewardNet, observations: Mapping[str, np.ndarray]) -> None:
    """Set the model's input standardisation from training observations ((N, ...) arrays per stream)."""
    obs = {k: torch.as_tensor(np.asarray(observations[k])) for k in model.config.vector_keys if k in observations}
    with torch.no_grad():
        model.normalize.fit(model.vector_input(obs))


def encode_frames(model: RewardNet, observations: Mapping[str, np.ndarray], batch_size: int = 256) -> dict[str, np.ndarray]:
    """One episode's observations (T, ...) per stream for a model on a frozen encoder: the cameras' frames replaced
    by their features under IMAGE_FEATURES, float32 (T, cameras x feature_dim), the vector streams as they are.
    The encoder never changes, so training computes each frame's features once instead of every step."""
    frames = {cam: observations[cam] for cam in model.config.cameras}
    n = len(frames[model.config.cameras[0]])
    chunks = [model.image_features({c: torch.from_numpy(np.array(f[i:i + batch_size])) for c, f in frames.items()})
              for i in range(0, n, batch_size)]  # np.array copies: stored episodes' arrays are read-only
    width = len(model.config.cameras) * model.config.image_encoder.feature_dim
    features = torch.cat(chunks).numpy() if chunks else np.zeros((0, width), np.float32)
    return {IMAGE_FEATURES: features, **{k: observations[k] for k in model.config.vector_keys}}


def input_keys_of(config: RewardModelConfig, observations: Mapping) -> tuple[str, ...]:
    """The streams a model of `config` reads from `observations`: its input keys, or for a model on a frozen
    encoder given its features already (`encode_frames`), IMAGE_FEATURES and the vector streams."""
    if config.image_encoder is not None and IMAGE_FEATURES in observations:
        return (IMAGE_FEATURES, *config.vector_keys)
    return config.input_keys


def shape_problem(config: RewardModelConfig, observations: Mapping[str, np.ndarray]) -> str | None:
    """Why one episode's observations (T, ...) per stream do not fit the model's vector inputs (a stream
    missing, or of another width: another env's episode); None if they do."""
    for name, width in config.vector_widths:
        if name not in observations:
            return f"no stream {name!r}; the model reads {', '.join(f'{n}[{w}]' for n, w in config.vector_widths)}"
        shape = np.shape(observations[name])
        if len(shape) != 2 or shape[1] != width:
            return f"stream {name!r} of shape {list(shape[1:])}, the model reads {name}[{width}]"
    return None


def predict_rewards(model: RewardNet, observations: Mapping[str, np.ndarray], batch_size: int = 256) -> np.ndarray:
    """Rewards of every step of one episode: observations (T, ...) per stream -> float32 (T,).

    Runs in eval mode (no keypoint noise) without gradients; restores the model's previous mode.
    """
    keys = input_keys_of(model.config, observations)
    missing = [k for k in keys if k not in observations]
    if missing:
        raise KeyError(f"observations lack streams {missing}; the model reads {keys}")
    problem = model.config.streams and shape_problem(model.config, observations)
    if problem:  # another env's model on an episode of other widths (the cage's models read as they always have)
        raise ValueError(problem)
    n = len(observations[keys[0]])
    was_training = model.training
    model.eval()
    out = []
    try:
        with torch.no_grad():
            for i in range(0, n, batch_size):
                # np.array copies: episode arrays are read-only views, which torch will not wrap
                chunk = {k: torch.from_numpy(np.array(observations[k][i : i + batch_size])) for k in keys}
                out.append(model(chunk).numpy())
    finally:
        model.train(was_training)
    return np.concatenate(out).astype(np.float32) if out else np.zeros(0, np.float32)
