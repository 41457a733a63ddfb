"""Training a reward model from sketched episodes (Sec. II-D of the sketching paper).

    examples = [(episode_data, sketch), ...]                 # or RewardExample / (arrays, sketch)
    model, report = train_reward_model(examples, RewardModelConfig(variant="state"), steps=2000, seed=0)
    save_reward_model(model, "models/lift_green")            # weights.safetensors + config.json
    model = load_reward_model("models/lift_green")

Several annotators' sketches of one episode are several examples sharing one episode id. The 90/10
train/validation split is by episode, so no sketch of a validation episode is ever trained on. Every
mini-batch draws `episodes_per_batch` examples and `frames_per_episode` frames of each, and the losses
compare frames only within an example (intra-episode pairs). Weights are stored as safetensors (never
pickle) with the config as JSON.

A pixel model on a pre-trained vision encoder (`RewardModelConfig.image_encoder`) takes that encoder's
weights (`train_reward_model(..., image_encoder=...)`, from `reward_service.vision.with_pretrained_encoder`);
the encoder is frozen, so every training and validation frame is encoded once, and the steps train the head
on those features.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import struct
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import safetensors.torch
import torch

from reward_service.losses import PAPER_CONSTANTS, SketchLossConstants, sketch_loss
from learner.pve.networks import ImageEncoder
from reward_service.networks import (
    IMAGE_FEATURES,
    RewardModelConfig,
    RewardNet,
    build_reward_model,
    encode_frames,
    fit_input_normalization,
    predict_rewards,
)
from wire.episode_file import EpisodeData

log = logging.getLogger(__name__)

WEIGHTS_FILE = "weights.safetensors"
CONFIG_FILE = "config.json"
FORMAT = "flywheel.reward_model.v1"
MAX_WEIGHTS_BYTES = 512 * 1024 * 1024


@dataclass(frozen=True)
class RewardExample:
    """One annotator's sketch of one episode: observations (T, ...) per stream and sketch (T,) in [0, 1]."""

    episode_id: str
    observations: Mapping[str, np.ndarray]
    sketch: np.ndarray
    annotator: str = ""

    def __post_init__(self) -> None:
        sketch = np.asarray(self.sketch, np.float32)
        if sketch.ndim != 1 or len(sketch) == 0 or not np.isfinite(sketch).all() or ((sketch < 0) | (sketch > 1)).any():
            raise ValueError(f"sketch of {self.episode_id} must be a non-empty (T,) array in [0, 1]")
        for name, arr in self.observations.items():
            if len(arr) != len(sketch):
                raise ValueError(f"{self.episode_id}: stream {name} has {len(arr)} steps, the sketch {len(sketch)}")
        object.__setattr__(self, "sketch", sketch)

    @property
    def num_steps(self) -> int:
        return len(self.sketch)


def _content_id(observations: Mapping[str, np.ndarray]) -> str:
    """An episode id for bare arrays: the hash of their bytes (so two sketches of one episode group)."""
    h = hashlib.sha256()
    for name in sorted(observations):
        h.update(name.encode())
        h.update(np.ascontiguousarray(observations[name]).tobytes())
    return h.hexdigest()[:32]


def as_example(item: RewardExample | tuple) -> RewardExample:
    """RewardExample from itself, (EpisodeData, sketch) or (observations mapping, sketch)."""
    if isinstance(item, RewardExample):
        return item
    source, sketch = item
    if isinstance(source, EpisodeData):
        if source.steps is None:
            raise ValueError(f"episode {source.start.episode_id} has no steps")
        return RewardExample(source.start.episode_id, source.steps.observations, sketch)
    if isinstance(source, Mapping):
        return RewardExample(_content_id(source), source, sketch)
    raise TypeError(f"expected RewardExample, (EpisodeData, sketch) or (mapping, sketch), got {type(source).__name__}")


def split_by_episode(episode_ids: Iterable[str], val_fraction: float = 0.1, seed: int = 0) -> tuple[list[str], list[str]]:
    """Deterministic train/validation split of the distinct episode ids: (train_ids, val_ids).

    At least one validation episode whenever there are two or more episodes and val_fraction > 0.
    """
    ids = sorted(set(episode_ids))
    order = np.random.default_rng(seed).permutation(len(ids))
    n_val = int(round(val_fraction * len(ids)))
    if val_fraction > 0 and len(ids) >= 2:
        n_val = min(max(n_val, 1), len(ids) - 1)
    val = sorted(ids[i] for i in order[:n_val])
    train = sorted(ids[i] for i in order[n_val:])
    return train, val


@dataclass(frozen=True)
class TrainConfig:
    """How to train (the network itself is RewardModelConfig)."""

    episodes_per_batch: int = 16
    """Examples (episode sketches) per mini-batch."""
    frames_per_episode: int = 16
    """Frames drawn from each example; the rank loss uses all their intra-example pairs."""
    learning_rate: float = 1e-3
    """Adam step size."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    val_fraction: float = 0.1
    """Fraction of distinct episodes held out for validation."""
    eval_every: int = 100
    """Steps between validation losses."""
    keep_best: bool = True
    """Return the weights of the lowest validation loss seen (else the last)."""
    constants: SketchLossConstants = PAPER_CONSTANTS
    """mu_s, mu_r, tau_s, tau_r1, tau_r2, lambda."""

    def __post_init__(self) -> None:
        if self.episodes_per_batch < 1 or self.frames_per_episode < 2:
            raise ValueError("need at least 1 episode and 2 frames per batch")
        if not 0 <= self.val_fraction < 1 or self.learning_rate <= 0 or self.eval_every < 1:
            raise ValueError(f"invalid training config {self}")


@dataclass
class TrainReport:
    """What happened in training; `to_json_dict()` for a metrics file."""

    steps: int
    train_episode_ids: list[str]
    val_episode_ids: list[str]
    train_examples: int
    val_examples: int
    train_loss: list[tuple[int, float]] = field(default_factory=list)  # (step, mean loss since last log)
    val_loss: list[tuple[int, float]] = field(default_factory=list)  # (step, validation loss)
    best_step: int = 0
    best_val_loss: float = float("nan")
    wall_time_s: float = 0.0
    encode_s: float | None = None  # a model on a frozen encoder: the seconds spent encoding every frame once

    def to_json_dict(self) -> dict:
        d = asdict(self)
        d["train_episode_ids"], d["val_episode_ids"] = len(self.train_episode_ids), len(self.val_episode_ids)
        if self.encode_s is None:  # the models without one report as before
            del d["encode_s"]
        return d


class SketchBatcher:
    """Draws mini-batches of intra-episode frames: observations (B*K, ...) and sketch/mask (B, K)."""

    def __init__(self, examples: Sequence[RewardExample], keys: tuple[str, ...], episodes: int, frames: int, seed: int):
        if not examples:
            raise ValueError("no training examples")
        self.examples, self.keys, self.episodes, self.frames = list(examples), keys, episodes, frames
        self.rng = np.random.default_rng(seed)

    def sample(self) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        b, k = self.episodes, self.frames
        chosen = self.rng.integers(len(self.examples), size=b)
        sketch = np.zeros((b, k), np.float32)
        mask = np.zeros((b, k), bool)
        rows: list[np.ndarray] = []
        for i, e in enumerate(chosen):
            ex = self.examples[e]
            n = min(k, ex.num_steps)
            idx = np.sort(self.rng.choice(ex.num_steps, size=n, replace=False))
            idx = np.concatenate((idx, np.full(k - n, idx[-1])))  # pad by repeating; masked out below
            rows.append(idx)
            sketch[i], mask[i, :n] = ex.sketch[idx], True
        obs = {
            key: torch.as_tensor(np.concatenate([self.examples[e].observations[key][idx] for e, idx in zip(chosen, rows)]))
            for key in self.keys
        }
        return obs, torch.as_tensor(sketch), torch.as_tensor(mask)


def validation_loss(model: RewardNet, examples: Sequence[RewardExample], constants: SketchLossConstants) -> float:
    """Mean total loss over examples, each over all of its frames (every intra-episode pair)."""
    if not examples:
        return float("nan")
    predictions: dict[str, np.ndarray] = {}  # one forward per episode, shared by its annotators
    losses = []
    for ex in examples:
        if ex.episode_id not in predictions:
            predictions[ex.episode_id] = predict_rewards(model, ex.observations)
        reward = torch.as_tensor(predictions[ex.episode_id])
        losses.append(float(sketch_loss(reward, torch.tensor(ex.sketch), constants=constants)["loss"]))
    return float(np.mean(losses))


def train_reward_model(
    examples: Sequence[RewardExample | tuple],
    config: RewardModelConfig,
    steps: int,
    seed: int = 0,
    train_config: TrainConfig = TrainConfig(),
    image_encoder: ImageEncoder | None = None,
) -> tuple[RewardNet, TrainReport]:
    """Train a reward model on sketched episodes: returns (model in eval mode, report).

    The validation split is by episode (seeded by `seed`); the validation loss is logged every
    `train_config.eval_every` steps and at the end. `image_encoder`: the weights of the pre-trained encoder
    that a config with `image_encoder` reads (and only such a config takes them), copied in and frozen.
    """
    began = time.perf_counter()
    torch.manual_seed(seed)
    if config.image_encoder is not None and image_encoder is None:
        raise ValueError("the config reads a pre-trained image encoder: training needs its weights (image_encoder=)")
    if config.image_encoder is None and image_encoder is not None:
        raise ValueError("image encoder weights given, but the config reads no pre-trained image encoder")
    all_examples = [as_example(x) for x in examples]
    train_ids, val_ids = split_by_episode((x.episode_id for x in all_examples), train_config.val_fraction, seed)
    train_set, val_ids_set = set(train_ids), set(val_ids)
    train_examples = [x for x in all_examples if x.episode_id in train_set]
    val_examples = [x for x in all_examples if x.episode_id in val_ids_set]
    model = build_reward_model(config)
    report = TrainReport(steps, train_ids, val_ids, len(train_examples), len(val_examples))
    keys = config.input_keys
    if image_encoder is not None:
        model.image_encoder.load_state_dict(image_encoder.state_dict())
        encoding = time.perf_counter()
        train_examples, val_examples = _encoded(model, train_examples), _encoded(model, val_examples)
        report.encode_s = time.perf_counter() - encoding
        keys = (IMAGE_FEATURES, *config.vector_keys)
    fit_input_normalization(model, _unique_vectors(train_examples, keys, config.vector_keys))
    trainable = [p for p in model.parameters() if p.requires_grad]  # not a frozen encoder's
    optimizer = torch.optim.AdamW(trainable, lr=train_config.learning_rate, weight_decay=train_config.weight_decay)
    batcher = SketchBatcher(train_examples, keys, train_config.episodes_per_batch, train_config.frames_per_episode, seed)
    best_state, running = None, []
    for step in range(1, steps + 1):
        model.train()
        obs, sketch, mask = batcher.sample()
        reward = model(obs).reshape(sketch.shape)  # (B, K)
        loss = sketch_loss(reward, sketch, mask, train_config.constants)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running.append(float(loss.detach()))
        if step % train_config.eval_every == 0 or step == steps:
            report.train_loss.append((step, float(np.mean(running))))
            running = []
            val = validation_loss(model, val_examples, train_config.constants)
            report.val_loss.append((step, val))
            log.info("step %d train loss %.4f val loss %.4f", step, report.train_loss[-1][1], val)
            if np.isfinite(val) and not val >= report.best_val_loss:  # first finite, or lower
                report.best_step, report.best_val_loss = step, val
                if train_config.keep_best:
                    best_state = copy.deepcopy(model.state_dict())
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    report.wall_time_s = time.perf_counter() - began
    return model, report


def _encoded(model: RewardNet, examples: Sequence[RewardExample]) -> list[RewardExample]:
    """The examples with their frames replaced by the frozen encoder's features (`encode_frames`), each episode
    encoded once however many annotators sketched it."""
    encoded: dict[str, dict[str, np.ndarray]] = {}
    out = []
    for ex in examples:
        if ex.episode_id not in encoded:
            encoded[ex.episode_id] = encode_frames(model, ex.observations)
        out.append(RewardExample(ex.episode_id, encoded[ex.episode_id], ex.sketch, ex.annotator))
    return out


def _unique_vectors(examples: Sequence[RewardExample], keys: tuple[str, ...],
                    vector_keys: tuple[str, ...] = ("proprio", "privileged")) -> dict[str, np.ndarray]:
    """Vector streams of the distinct training episodes, stacked (N, D), for input standardisation."""
    seen: dict[str, RewardExample] = {}
    for ex in examples:
        seen.setdefault(ex.episode_id, ex)
    vector_keys = [k for k in keys if k in vector_keys]
    return {k: np.concatenate([np.asarray(ex.observations[k]) for ex in seen.values()]) for k in vector_keys}


# ---------------------------------------------------------------------------------------------
# weights: safetensors (never pickle) + the config as JSON


def reward_model_to_bytes(model: RewardNet) -> bytes:
    """The model's weights and buffers as safetensors bytes, its config JSON in the header metadata."""
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT, "config": json.dumps(model.config.to_json_dict(), sort_keys=True)}
    return safetensors.torch.save(tensors, metadata=metadata)


def _safetensors_metadata(data: bytes) -> dict[str, str]:
    # safetensors layout: u64 little-endian header length, then that many bytes of JSON
    if len(data) < 8:
        raise ValueError("not a safetensors file: shorter than its header length")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise ValueError("not a safetensors file: header runs past the end")
    return json.loads(data[8 : 8 + n]).get("__metadata__", {}) or {}


def reward_model_from_bytes(data: bytes, config: RewardModelConfig | None = None) -> RewardNet:
    """Rebuild a model from `reward_model_to_bytes` output; the names, shapes and dtypes must match exactly.

    config: the expected config; where None, the one in the file's metadata is used.
    """
    if len(data) > MAX_WEIGHTS_BYTES:
        raise ValueError(f"weights of {len(data)} bytes exceed the {MAX_WEIGHTS_BYTES}-byte cap")
    meta = _safetensors_metadata(data)
    if meta.get("format") != FORMAT:
        raise ValueError(f"not a reward model file (format {meta.get('format')!r}, expected {FORMAT!r})")
    stored = RewardModelConfig.from_json_dict(json.loads(meta["config"]))
    if config is not None and config != stored:
        raise ValueError(f"weights are for {stored}, expected {config}")
    model = build_reward_model(stored)
    tensors = safetensors.torch.load(data)
    expected = model.state_dict()
    if set(tensors) != set(expected):
        raise ValueError(f"tensor names differ: missing {sorted(set(expected) - set(tensors))}, "
                         f"unexpected {sorted(set(tensors) - set(expected))}")
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape or tensor.dtype != expected[name].dtype:
            raise ValueError(f"{name}: stored {tensor.dtype}{list(tensor.shape)}, "
                             f"expected {expected[name].dtype}{list(expected[name].shape)}")
    model.load_state_dict(tensors, strict=True)
    model.eval()
    return model


def save_reward_model(model: RewardNet, directory: str | os.PathLike) -> Path:
    """Write `directory`/weights.safetensors and `directory`/config.json; returns the directory."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    for name, payload in ((WEIGHTS_FILE, reward_model_to_bytes(model)),
                          (CONFIG_FILE, json.dumps(model.config.to_json_dict(), indent=2, sort_keys=True).encode())):
        tmp = out / (name + ".tmp")
        tmp.write_bytes(payload)
        os.replace(tmp, out / name)
    return out


def load_reward_model(directory: str | os.PathLike) -> RewardNet:
    """Load what `save_reward_model` wrote; config.json must agree with the weights' own metadata."""
    d = Path(directory)
    config = RewardModelConfig.from_json_dict(json.loads((d / CONFIG_FILE).read_text()))
    return reward_model_from_bytes((d / WEIGHTS_FILE).read_bytes(), config)
