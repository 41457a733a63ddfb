"""The online learners' actor network and its weights payload: one definition for the learner and the actors.

`learner/online/sac.py` trains `GaussianActor` (SAC) or `DeterministicActor` (DDPG) on state features;
actors run it as `--policy online:<name>` from the weights the online learner broadcasts. What both
sides must agree on lives here: the networks, the feature vector (`StateFeatures`: which entries of
the "proprio" and "privileged" streams, in order) and the observation normaliser (mean and std, sent
as tensors next to the actor's). The payload is safetensors; its metadata holds the
`OnlineActorConfig`, and it is checked name by name, shape by shape, dtype by dtype, size-capped, by
`learner.weights.load_policy_safetensors` before anything is loaded (non-finite values refused too). Never pickle.

SAC-PVE (thesis ch. 6): the features may instead be `PixelFeatures`, a frozen pre-trained encoder's
(`learner.pve.networks.ImageEncoder`) features of some cameras followed by proprio entries; `FrozenEncoder`
computes them, and the encoder's weights travel in the same payload as "encoder.*", checked like the
actor's, so an actor runs exactly the encoder the learner's features came from.

    data = actor_to_safetensors(config, tensors)            # learner: actor.* + obs_mean + obs_std (+ encoder.*)
    net = actor_from_safetensors(data, max_bytes=64 << 20)  # actor: validated, or WeightsError
    action = net.act(net.features(obs), explore=True, rng=rng)   # float32 (A,) in [-1, 1]
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass

import numpy as np
import safetensors.torch
import torch
from torch import nn

from learner.pve.config import EncoderConfig
from learner.pve.networks import ImageEncoder
from learner.weights import check_spec_size, load_policy_safetensors, sender_config, state_spec
from wire.messages import IMAGE_KINDS
from wire.policy_weights import Spec, WeightsError, read_header

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
MAX_HIDDEN_LAYERS = 16
"""A sender's config may ask for any depth; building even the meta network of thousands of layers takes
seconds, so deeper configs are refused outright."""
FORMAT = "flywheel-online-actor/1"
ALGORITHMS = ("sac", "ddpg")


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class GaussianActor(nn.Module):
    """obs (B, D) -> tanh(N(mu, sigma)) actions (B, A) with their log-probabilities (B,)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 2 * action_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self(obs)
        std = log_std.exp()
        pre = mean + std * torch.randn_like(mean)  # reparameterised
        action = torch.tanh(pre)
        # log N(pre) minus the log-Jacobian of tanh, in the stable form 2 (log 2 - x - softplus(-2x))
        log_prob = (-0.5 * ((pre - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2.0) - pre - nn.functional.softplus(-2 * pre))).sum(-1)
        return action, log_prob

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


class DeterministicActor(nn.Module):
    """obs (B, D) -> tanh actions (B, A)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, action_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return self(obs)


@dataclass(frozen=True)
class StateFeatures:
    """The state feature vector, float32: proprio[proprio_indices], then privileged[privileged_indices], then
    for each (name, indices) of `streams` that stream's [indices] (any env's 1-D streams, by name: a
    Gymnasium env's "state")."""

    proprio_indices: tuple[int, ...] = ()
    privileged_indices: tuple[int, ...] = ()
    streams: tuple[tuple[str, tuple[int, ...]], ...] = ()
    """(stream name, indices) pairs after the cage's two streams, in order; a name at most once, never
    "proprio" or "privileged" (those have their own fields)."""

    def __post_init__(self) -> None:
        for name in ("proprio_indices", "privileged_indices"):
            object.__setattr__(self, name, _indices(name, getattr(self, name)))
        if not isinstance(self.streams, (list, tuple)):
            raise ValueError(f"streams must be a list of [name, indices] pairs, got {self.streams!r}"[:200])
        streams = []
        for pair in self.streams:
            if not isinstance(pair, (list, tuple)) or len(pair) != 2 or not isinstance(pair[0], str):
                raise ValueError(f"streams entries must be [name, indices] pairs, got {pair!r}"[:200])
            streams.append((pair[0], _indices(f"streams[{pair[0]!r}]", pair[1])))
        names = [n for n, _ in streams]
        if len(set(names)) != len(names) or {"proprio", "privileged"} & set(names):
            raise ValueError(f"streams must name each stream once and not proprio or privileged, got {names}"[:200])
        object.__setattr__(self, "streams", tuple(streams))
        if not self.dim:
            raise ValueError("StateFeatures selects nothing")

    @property
    def parts(self) -> tuple[tuple[str, tuple[int, ...]], ...]:
        """Every (stream name, indices) the vector reads, in order, empty selections left out."""
        cage = (("proprio", self.proprio_indices), ("privileged", self.privileged_indices))
        return tuple((n, i) for n, i in cage + self.streams if i)

    @property
    def dim(self) -> int:
        return sum(len(i) for _, i in self.parts)

    def __call__(self, obs: dict) -> np.ndarray:
        """{stream: (..., width)} -> float32 (..., dim); works on one step or a whole episode."""
        parts = [np.asarray(obs[name])[..., list(indices)] for name, indices in self.parts]
        return np.concatenate(parts, axis=-1).astype(np.float32)

    def to_json_dict(self) -> dict:
        """As the weights' metadata and checkpoints carry it; `streams` only when it selects something (the
        cage's features read exactly as before it existed)."""
        d: dict = {"proprio_indices": list(self.proprio_indices), "privileged_indices": list(self.privileged_indices)}
        if self.streams:
            d["streams"] = [[name, list(indices)] for name, indices in self.streams]
        return d


def _indices(name: str, values) -> tuple[int, ...]:
    if not isinstance(values, (list, tuple)) or not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool)
                                                         for i in values):
        raise ValueError(f"{name} must be a list of integers, got {values!r}"[:200])
    out = tuple(int(i) for i in values)
    if any(i < 0 for i in out):
        raise ValueError(f"{name} must be non-negative, got {out}"[:200])
    return out


def features_of_streams(streams) -> StateFeatures:
    """Every value of every 1-D numeric stream that is not an image (`wire.messages.StreamSpec`s, as an
    episode's start declares them), in order: the state features of an env the learner knows nothing else
    about. ValueError if there is none."""
    cage, other = {}, []
    for s in streams:
        if s.kind in IMAGE_KINDS or len(s.shape) != 1:
            continue
        if s.name in ("proprio", "privileged"):
            cage[s.name] = tuple(range(s.shape[0]))
        else:
            other.append((s.name, tuple(range(s.shape[0]))))
    if not cage and not other:
        raise ValueError(f"no 1-D state stream among {[f'{s.name}{list(s.shape)}' for s in streams]}: "
                         "the online learner reads vectors, not images")
    return StateFeatures(cage.get("proprio", ()), cage.get("privileged", ()), tuple(other))


SHA256_HEX = re.compile(r"[0-9a-f]{64}")
ENCODE_CHUNK = 64
"""Frames encoded per forward pass when a whole episode is featurised (bounds the activations' memory)."""


@dataclass(frozen=True)
class PixelFeatures:
    """SAC-PVE's input vector, float32: the frozen encoder's features of each of `cameras` in order (its
    `feature_dim` each), then the robot's `proprio` entries: the thesis's s~ = (s~_image, s_proprioception),
    ch. 6. The description only (JSON-able, for the weights' metadata and checkpoints); `FrozenEncoder`
    computes it with the encoder's weights."""

    encoder: EncoderConfig
    """The encoder's network, as its file's header carries it."""
    cameras: tuple[str, ...]
    """The cameras whose features are read, some of the encoder's own, in this order."""
    proprio: StateFeatures
    """Which proprio entries follow the image features: proprio only, never privileged state (a pixel
    policy does not see the objects' true state)."""
    encoder_sha256: str
    """sha256 of the encoder's weights file: which encoder made the features (records, checkpoints)."""

    def __post_init__(self) -> None:
        if not isinstance(self.encoder, EncoderConfig) or not isinstance(self.proprio, StateFeatures):
            raise ValueError("PixelFeatures needs an EncoderConfig and a StateFeatures")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not self.cameras or len(set(self.cameras)) != len(self.cameras) or not set(self.cameras) <= set(self.encoder.cameras):
            raise ValueError(f"cameras must be distinct ones of the encoder's {list(self.encoder.cameras)}, "
                             f"got {list(self.cameras)}"[:200])
        if self.proprio.privileged_indices or self.proprio.streams:
            raise ValueError("a pixel policy's vector part reads proprio only, not privileged state or other streams")
        if not isinstance(self.encoder_sha256, str) or not SHA256_HEX.fullmatch(self.encoder_sha256):
            raise ValueError(f"encoder_sha256 must be 64 lowercase hex digits, got {self.encoder_sha256!r}"[:200])

    @property
    def image_dim(self) -> int:
        return len(self.cameras) * self.encoder.feature_dim

    @property
    def dim(self) -> int:
        return self.image_dim + self.proprio.dim

    def to_json_dict(self) -> dict:
        return {"encoder": self.encoder.to_json_dict(), "cameras": list(self.cameras),
                "proprio": self.proprio.to_json_dict(), "encoder_sha256": self.encoder_sha256}

    @classmethod
    def from_json_dict(cls, d: dict) -> PixelFeatures:
        if not isinstance(d, dict) or set(d) != {"encoder", "cameras", "proprio", "encoder_sha256"}:
            raise ValueError(f"pixel features must have encoder, cameras, proprio and encoder_sha256, got {d!r}"[:200])
        if not isinstance(d["proprio"], dict):
            raise ValueError("pixel features' proprio must be an object")
        return cls(EncoderConfig.from_json_dict(d["encoder"]), tuple(d["cameras"]), StateFeatures(**d["proprio"]),
                   d["encoder_sha256"])


class FrozenEncoder:
    """`PixelFeatures` computed: obs {camera: uint8 (H, W, 3) or (T, H, W, 3), "proprio": ...} -> float32
    (dim,) or (T, dim), as `StateFeatures` is called. The encoder is frozen here: eval mode, no parameter
    requires a gradient, run under inference mode, so nothing the agent learns reaches it."""

    def __init__(self, spec: PixelFeatures, encoder: ImageEncoder) -> None:
        self.spec = spec
        self.encoder = encoder.eval().requires_grad_(False)

    @property
    def dim(self) -> int:
        return self.spec.dim

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.spec.cameras

    def to_json_dict(self) -> dict:
        return self.spec.to_json_dict()

    def image_state(self, obs: dict) -> np.ndarray:
        """The cameras' features concatenated: float32 (..., len(cameras) x feature_dim)."""
        missing = [c for c in self.spec.cameras if c not in obs]
        if missing:
            raise KeyError(f"the observation lacks the encoder's cameras {missing}")
        one_step = np.asarray(obs[self.spec.cameras[0]]).ndim == 3
        parts = []
        with torch.inference_mode():
            for camera in self.spec.cameras:
                frames = np.asarray(obs[camera])
                frames = frames[None] if one_step else frames
                parts.append(torch.cat([self.encoder.encode(frames[i:i + ENCODE_CHUNK])
                                        for i in range(0, len(frames), ENCODE_CHUNK)]))
        state = torch.cat(parts, dim=-1).numpy()  # (T, K x F)
        return state[0] if one_step else state

    def __call__(self, obs: dict) -> np.ndarray:
        return np.concatenate([self.image_state(obs), self.spec.proprio(obs)], axis=-1).astype(np.float32)


@dataclass(frozen=True)
class OnlineActorConfig:
    """What an actor needs to rebuild the learner's actor: carried in the weights' metadata."""

    algorithm: str
    """"sac" (tanh-Gaussian, explores by sampling) or "ddpg" (deterministic, explores with N(0, noise))."""
    action_dim: int
    hidden_dims: tuple[int, ...]
    features: StateFeatures | PixelFeatures
    """The input: privileged state entries, or (SAC-PVE) the encoder's features of cameras + proprio, the
    encoder's weights then travelling in the payload as "encoder.*"."""
    exploration_noise: float = 0.2
    """DDPG: std of the Gaussian noise on actions while exploring."""

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")
        if not isinstance(self.hidden_dims, (list, tuple)) or len(self.hidden_dims) > MAX_HIDDEN_LAYERS \
                or not all(isinstance(h, int) and not isinstance(h, bool) for h in self.hidden_dims):
            raise ValueError(f"hidden_dims must be at most {MAX_HIDDEN_LAYERS} integers, got {self.hidden_dims!r}"[:200])
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        if not 1 <= self.action_dim <= 64 or not self.hidden_dims or not all(1 <= h <= 4096 for h in self.hidden_dims):
            raise ValueError(f"bad sizes: action_dim {self.action_dim}, hidden_dims {self.hidden_dims}")
        if not (math.isfinite(self.exploration_noise) and self.exploration_noise >= 0):
            raise ValueError(f"exploration_noise must be >= 0, got {self.exploration_noise}")
        if not isinstance(self.features, (StateFeatures, PixelFeatures)):
            raise ValueError(f"features must be StateFeatures or PixelFeatures, got {type(self.features).__name__}")

    def to_json_dict(self) -> dict:
        d = asdict(self)
        d["hidden_dims"] = list(self.hidden_dims)
        d["features"] = self.features.to_json_dict()
        return d

    @classmethod
    def from_json_dict(cls, d: dict) -> OnlineActorConfig:
        f = d["features"]
        features = PixelFeatures.from_json_dict(f) if isinstance(f, dict) and "encoder" in f else StateFeatures(**f)
        return cls(algorithm=d["algorithm"], action_dim=int(d["action_dim"]), hidden_dims=tuple(d["hidden_dims"]),
                   features=features, exploration_noise=float(d["exploration_noise"]))


def input_problems(features: StateFeatures | PixelFeatures, shapes: dict[str, tuple[int, ...]]) -> list[str]:
    """Why an env (or a stored episode) whose streams have the per-step `shapes` cannot give `features`; []
    if it can. Pixel features need each camera as an (H, W, 3) image stream (actors record them with
    --cameras) and their proprio entries."""
    problems = []
    if isinstance(features, PixelFeatures):
        for camera in features.cameras:
            shape = shapes.get(camera)
            if shape is None or len(shape) != 3 or shape[-1] != 3:
                problems.append(f"camera {camera!r} is {list(shape) if shape else 'not recorded'}: the encoder reads "
                                "it as an (H, W, 3) image (run the actor with --cameras)")
        features = features.proprio
    for name, indices in features.parts:
        shape = shapes.get(name)
        if shape is None or len(shape) != 1 or max(indices) >= shape[0]:
            problems.append(f"stream {name!r} {list(shape) if shape else 'missing'} does not hold indices up to {max(indices)}")
    return problems


class OnlineActorNet(nn.Module):
    """The normaliser ((x - obs_mean) / obs_std) and the actor, as the actors run it; with pixel features also
    the frozen image encoder that makes them (`features`)."""

    def __init__(self, config: OnlineActorConfig) -> None:
        super().__init__()
        self.config = config
        cls = GaussianActor if config.algorithm == "sac" else DeterministicActor
        self.actor = cls(config.features.dim, config.action_dim, config.hidden_dims)
        self.register_buffer("obs_mean", torch.zeros(config.features.dim))
        self.register_buffer("obs_std", torch.ones(config.features.dim))
        pixels = isinstance(config.features, PixelFeatures)
        self.encoder = ImageEncoder(config.features.encoder) if pixels else None
        self._features = FrozenEncoder(config.features, self.encoder) if pixels else config.features

    def features(self, observation: dict) -> np.ndarray:
        """{stream: per-step array} -> float32 (D,): what `act` takes (the encoder runs here for pixels)."""
        return self._features(observation)

    @torch.no_grad()
    def act(self, features: np.ndarray, explore: bool, rng: np.random.Generator) -> np.ndarray:
        """float32 (A,) in [-1, 1]: SAC samples tanh(N(mu, sigma)), DDPG adds N(0, noise); noise drawn from `rng`."""
        obs = ((torch.as_tensor(features, dtype=torch.float32) - self.obs_mean) / self.obs_std).reshape(1, -1)
        if self.config.algorithm == "sac":
            mean, log_std = self.actor(obs)
            pre = mean[0].numpy()
            if explore:
                pre = pre + np.exp(log_std[0].numpy()) * rng.standard_normal(pre.shape)
            return np.tanh(pre).astype(np.float32)
        action = self.actor(obs)[0].numpy()
        if explore:
            action = action + rng.normal(0.0, self.config.exploration_noise, action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def actor_spec(config: OnlineActorConfig) -> Spec:
    """Names, shapes and dtype codes of the tensors of the `OnlineActorNet` that `config` builds (on the meta
    device: nothing is allocated for a config of absurd sizes)."""
    with torch.device("meta"):
        return state_spec(OnlineActorNet(config))


def actor_to_safetensors(config: OnlineActorConfig, tensors: dict[str, torch.Tensor]) -> bytes:
    """`tensors` ("actor.<...>", "obs_mean", "obs_std", with pixel features "encoder.<...>") as safetensors
    bytes with `config` in the metadata."""
    tensors = {k: v.detach().contiguous().clone() for k, v in tensors.items()}
    metadata = {"format": FORMAT, "config": json.dumps(config.to_json_dict())}
    return safetensors.torch.save(tensors, metadata=metadata)


def actor_from_safetensors(data: bytes, max_bytes: int) -> OnlineActorNet:
    """Validate received bytes (format, config, every tensor) and build the actor; raises WeightsError."""
    metadata = read_header(data).get("__metadata__") or {}
    if metadata.get("format") != FORMAT:
        raise WeightsError(f"not online-actor weights: format {metadata.get('format')!r}, expected {FORMAT!r}")
    try:
        config = OnlineActorConfig.from_json_dict(json.loads(metadata["config"]))
    except (KeyError, TypeError, ValueError, RecursionError) as e:
        raise WeightsError(f"weights carry no valid online-actor config: {e}") from None
    with sender_config(config):
        spec = check_spec_size(actor_spec(config), max_bytes)  # before the real network is built
        net = OnlineActorNet(config)
        net.load_state_dict(load_policy_safetensors(data, spec, max_bytes), strict=True)
    return net.eval()
