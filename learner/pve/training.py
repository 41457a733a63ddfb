"""Training the pre-trained vision encoder on labelled episodes, and its versioned files.

    frames = labelled_frames(episodes, config, max_frames_per_episode=200)  # [(episode_id, StepBatch)] of --labels episodes
    config = dataclasses.replace(config, regression_dim=frames.state.shape[1])
    model, report = train_encoder(frames, config, TrainConfig(steps=2000))
    path = save_encoder(model, "models/encoder", {"losses": ...})   # models/encoder/v<n>/
    model = load_encoder(path)                                        # refuses anything but such a file

Frames are decoded once, every camera resized to `image_size` (RGB by area, labels by nearest pixel),
and kept as uint8 / float32 tensors; a mini-batch is `batch_size` frames drawn uniformly from the
training episodes, each with every camera's image. The train/validation split is by episode (the reward
models' `split_by_episode`). Weights are safetensors (never pickle) whose metadata carries the config;
the JSON beside them says what trained them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import safetensors.torch
import torch

from learner.pve.config import EncoderConfig, TrainConfig
from learner.pve.losses import LOSS_NAMES, pve_losses
from learner.pve.networks import ImageEncoder, PveModel, resize_labels, resize_rgb
from learner.weights import check_spec_size, state_spec
from reward_service.training import split_by_episode
from wire.messages import StepBatch
from wire.policy_weights import WeightsError, check_policy_safetensors, read_header

log = logging.getLogger(__name__)

FORMAT = "flywheel.pve_encoder.v1"
WEIGHTS_FILE = "encoder.safetensors"
METADATA_FILE = "encoder.json"
MAX_WEIGHTS_BYTES = 256 << 20
DEPTH, SEGMENTATION = "_depth", "_segmentation"  # actors.cage.labels' stream suffixes


class LabelsMissing(ValueError):
    """A selected episode lacks a stream the encoder trains on (recorded without --labels, other cameras)."""


@dataclass
class LabelledFrames:
    """Frames of labelled episodes at the encoder's size, every camera in config order (K of them).

    rgb uint8 (N, K, 3, S, S); depth float32 (N, K, S, S) metres, clipped; segmentation uint8 (N, K, S, S);
    state float32 (N, D) the regression target, raw; episode (N,) int index into `episode_ids`."""

    rgb: torch.Tensor
    depth: torch.Tensor
    segmentation: torch.Tensor
    state: torch.Tensor
    episode: torch.Tensor
    episode_ids: list[str]

    def __len__(self) -> int:
        return len(self.episode)

    def subset(self, episode_ids: Iterable[str]) -> LabelledFrames:
        wanted = {self.episode_ids.index(e) for e in episode_ids}
        keep = torch.tensor([int(e) in wanted for e in self.episode], dtype=torch.bool)
        return LabelledFrames(self.rgb[keep], self.depth[keep], self.segmentation[keep], self.state[keep],
                              self.episode[keep], self.episode_ids)

    def batch(self, index: torch.Tensor, model: PveModel) -> dict[str, torch.Tensor]:
        """The frames at `index`: rgb, depth, segmentation and the standardised state."""
        return {"rgb": self.rgb[index], "depth": self.depth[index], "segmentation": self.segmentation[index],
                "state": model.standardize_state(self.state[index])}


def labelled_frames(episodes: Iterable[tuple[str, StepBatch]], config: EncoderConfig,
                    max_frames_per_episode: int | None = None) -> LabelledFrames:
    """Decode labelled episodes into frames at the encoder's size; at most `max_frames_per_episode` evenly
    spaced frames of each. Raises LabelsMissing naming the episode and stream an episode lacks, ValueError
    if the regression targets' lengths differ or nothing is left."""
    s = config.image_size
    parts: dict[str, list[torch.Tensor]] = {"rgb": [], "depth": [], "segmentation": [], "state": [], "episode": []}
    ids: list[str] = []
    for episode_id, steps in episodes:
        need = [*config.cameras, *(c + DEPTH for c in config.cameras), *(c + SEGMENTATION for c in config.cameras),
                *config.regression_streams]
        absent = [n for n in need if n not in steps.observations]
        if absent:
            labels = any(n.endswith((DEPTH, SEGMENTATION)) for n in absent)
            hint = " (recorded without --labels?)" if labels else ""
            raise LabelsMissing(f"episode {episode_id} has no {', '.join(absent)} stream{'s' * (len(absent) > 1)}{hint}; "
                                f"it has {', '.join(sorted(steps.observations))}")
        t = steps.num_steps
        pick = np.arange(t) if not max_frames_per_episode or t <= max_frames_per_episode else \
            np.unique(np.linspace(0, t - 1, max_frames_per_episode).round().astype(int))
        obs = {k: steps.observations[k][pick] for k in need}
        rgb, depth, seg = [], [], []
        for c in config.cameras:
            rgb.append((resize_rgb(torch.as_tensor(obs[c]), s) * 255.0).round().to(torch.uint8))
            d = torch.as_tensor(np.asarray(obs[c + DEPTH], np.float32))
            depth.append(resize_labels(torch.nan_to_num(d, nan=config.depth_clip_m).clamp(0, config.depth_clip_m), s))
            seg.append(resize_labels(torch.as_tensor(np.asarray(obs[c + SEGMENTATION], np.uint8)), s))
        state = np.concatenate([np.asarray(obs[k], np.float32).reshape(len(pick), -1) for k in config.regression_streams], axis=1)
        if parts["state"] and state.shape[1] != parts["state"][0].shape[1]:
            raise ValueError(f"episode {episode_id}: regression target of {state.shape[1]} values, "
                             f"the first episode's of {parts['state'][0].shape[1]}")
        if int(seg[0].max()) >= config.num_classes:
            raise ValueError(f"episode {episode_id}: segmentation class {int(seg[0].max())} >= num_classes {config.num_classes}")
        parts["rgb"].append(torch.stack(rgb, 1))
        parts["depth"].append(torch.stack(depth, 1))
        parts["segmentation"].append(torch.stack(seg, 1))
        parts["state"].append(torch.as_tensor(state))
        parts["episode"].append(torch.full((len(pick),), len(ids), dtype=torch.int64))
        ids.append(episode_id)
    if not ids:
        raise ValueError("no episodes")
    cat = {k: torch.cat(v) for k, v in parts.items()}
    return LabelledFrames(cat["rgb"], cat["depth"], cat["segmentation"], cat["state"], cat["episode"], ids)


@dataclass
class TrainReport:
    """What a training did; `to_json_dict()` for the encoder's metadata."""

    steps: int
    train_episodes: int
    val_episodes: int
    train_frames: int
    val_frames: int
    train_loss: list[dict] = field(default_factory=list)  # {"step", each of LOSS_NAMES}: mean of each step's batch
    val_loss: list[dict] = field(default_factory=list)  # {"step", each of LOSS_NAMES}: over the validation frames
    wall_time_s: float = 0.0

    def to_json_dict(self) -> dict:
        return dict(self.__dict__)


def evaluate(model: PveModel, frames: LabelledFrames, batch_size: int = 64) -> dict[str, float]:
    """Every loss over all `frames` (frame-weighted means of batches), in eval mode without gradients."""
    model.eval()
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            index = torch.arange(start, min(start + batch_size, len(frames)))
            losses = pve_losses(model(frames.rgb[index]), frames.batch(index, model), model.config)
            for k in LOSS_NAMES:
                sums[k] += float(losses[k]) * len(index)
    return {k: v / max(len(frames), 1) for k, v in sums.items()}


def train_encoder(frames: LabelledFrames, config: EncoderConfig, train: TrainConfig,
                  on_eval: Callable[[int, dict, dict | None], None] | None = None) -> tuple[PveModel, TrainReport]:
    """Train on `frames` (split by episode): returns (model in eval mode, report). The training loss of
    every step is logged (its batch's), the validation loss every `eval_every` steps and at the end;
    `on_eval(step, train losses since the last, validation losses or None)` is called then too."""
    began = time.perf_counter()
    torch.manual_seed(train.seed)
    if frames.state.shape[1] != config.regression_dim:
        raise ValueError(f"regression target has {frames.state.shape[1]} values, the config {config.regression_dim}")
    train_ids, val_ids = split_by_episode(frames.episode_ids, train.val_fraction, train.seed)
    train_set, val_set = frames.subset(train_ids), frames.subset(val_ids)
    model = PveModel(config)
    model.fit_state_normalization(train_set.state.numpy())
    optimizer = torch.optim.Adam(model.parameters(), lr=train.learning_rate)
    generator = torch.Generator().manual_seed(train.seed)
    report = TrainReport(train.steps, len(train_ids), len(val_ids), len(train_set), len(val_set))
    window: list[dict[str, float]] = []
    for step in range(1, train.steps + 1):
        model.train()
        index = torch.randint(len(train_set), (train.batch_size,), generator=generator)
        losses = pve_losses(model(train_set.rgb[index]), train_set.batch(index, model), config)
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        optimizer.step()
        values = {k: float(losses[k].detach()) for k in LOSS_NAMES}
        if not math.isfinite(values["total"]):
            raise FloatingPointError(f"the total loss is {values['total']} at step {step}")
        report.train_loss.append({"step": step, **values})
        window.append(values)
        if step % train.eval_every == 0 or step == train.steps:
            val = {"step": step, **evaluate(model, val_set)} if len(val_set) else None
            if val is not None:
                report.val_loss.append(val)
            mean = {k: float(np.mean([w[k] for w in window])) for k in LOSS_NAMES}
            window = []
            if on_eval is not None:
                on_eval(step, mean, val)
    model.eval()
    report.wall_time_s = time.perf_counter() - began
    return model, report


# ---------------------------------------------------------------------------------------------
# files: <out>/v<n>/encoder.safetensors (weights, config in the header) + encoder.json (what trained it)


def encoder_to_bytes(model: PveModel) -> bytes:
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    return safetensors.torch.save(tensors, metadata={"format": FORMAT, "config": json.dumps(model.config.to_json_dict(),
                                                                                            sort_keys=True)})


def encoder_from_bytes(data: bytes, expected: EncoderConfig | None = None, max_bytes: int = MAX_WEIGHTS_BYTES) -> PveModel:
    """Rebuild an encoder from `encoder_to_bytes` output, refusing (WeightsError, one line) anything else:
    not safetensors, another format, a config that does not build or asks for more than `max_bytes`,
    tensors whose names, shapes or dtypes differ from that config's network, NaN or infinite values, or
    a config other than `expected` (where given)."""
    header = read_header(data)  # WeightsError for a pickle, a truncated file, a header bomb
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise WeightsError(f"not a vision encoder file (format {got!r}, expected {FORMAT!r})")
    try:
        config = EncoderConfig.from_json_dict(json.loads(meta.get("config", "")))
    except (ValueError, TypeError) as e:
        raise WeightsError(f"the encoder file's config is not valid: {e}") from None
    if expected is not None and config != expected:
        differ = sorted(k for k in config.__dataclass_fields__ if getattr(config, k) != getattr(expected, k))
        raise WeightsError(f"the encoder file's config differs from its metadata in {', '.join(differ)}")
    with torch.device("meta"):  # the sizes a config asks for, checked before anything is allocated
        spec = check_spec_size(state_spec(PveModel(config)), max_bytes)
    check_policy_safetensors(data, spec, max_bytes)  # names, shapes, dtypes, offsets
    tensors = safetensors.torch.load(bytes(data))
    bad = sorted(k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:
        raise WeightsError(f"the encoder's weights hold NaN or infinite values in {bad[:5]}")
    model = PveModel(config)
    model.load_state_dict(tensors, strict=True)
    model.eval()
    return model


def next_version_dir(out: str | os.PathLike) -> tuple[int, Path]:
    """(n, out/v<n>) for the first n above every existing out/v<k>."""
    out = Path(out)
    taken = [int(m.group(1)) for p in (out.iterdir() if out.is_dir() else ()) if (m := re.fullmatch(r"v(\d+)", p.name))]
    n = max(taken, default=0) + 1
    return n, out / f"v{n}"


def save_encoder(model: PveModel, out: str | os.PathLike, metadata: dict) -> Path:
    """Write the next version under `out`: v<n>/encoder.safetensors and v<n>/encoder.json (`metadata` plus
    format, version and config); returns v<n>. The weights are written first, the JSON last."""
    version, directory = next_version_dir(out)
    directory.mkdir(parents=True, exist_ok=False)
    doc = {"format": FORMAT, "version": version, "config": model.config.to_json_dict(), **metadata}
    for name, payload in ((WEIGHTS_FILE, encoder_to_bytes(model)),
                          (METADATA_FILE, json.dumps(doc, indent=2, sort_keys=True).encode())):
        tmp = directory / (name + ".tmp")
        tmp.write_bytes(payload)
        os.replace(tmp, directory / name)
    return directory


def encoder_file(path: str | os.PathLike) -> Path:
    """The weights file of v<n>/ (its encoder.safetensors), or `path` itself if it is a file."""
    path = Path(path)
    return path / WEIGHTS_FILE if path.is_dir() else path


def load_encoder(path: str | os.PathLike, max_bytes: int = MAX_WEIGHTS_BYTES) -> PveModel:
    """Load v<n>/ as `save_encoder` wrote it (or its encoder.safetensors itself): WeightsError for a file
    that is not such an encoder, whose weights do not fit its config, or whose encoder.json disagrees."""
    weights = encoder_file(path)
    size = weights.stat().st_size
    if size > max_bytes:
        raise WeightsError(f"{weights}: {size} bytes, over the limit of {max_bytes}")
    expected = None
    meta_file = weights.parent / METADATA_FILE
    if meta_file.exists():
        try:
            doc = json.loads(meta_file.read_text())
            expected = EncoderConfig.from_json_dict(doc["config"])
        except (ValueError, KeyError, TypeError) as e:
            raise WeightsError(f"{meta_file}: not an encoder's metadata ({e})") from None
    return encoder_from_bytes(weights.read_bytes(), expected, max_bytes)


class EncoderRefused(ValueError):
    """An encoder that cannot be used: no such file, not an encoder's, or without the cameras asked for."""


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class PretrainedEncoder:
    """A trained encoder as its consumers take it: the image encoder alone (no decoders, no regression head),
    frozen (eval mode, no parameter requiring a gradient), the cameras chosen, and its file's sha256."""

    encoder: ImageEncoder
    config: EncoderConfig
    cameras: tuple[str, ...]
    sha256: str


def load_pretrained_encoder(path: str | os.PathLike, cameras: tuple[str, ...] = ()) -> PretrainedEncoder:
    """The encoder at `path` (a v<n>/ directory or its encoder.safetensors), frozen, reading `cameras` (empty:
    all of the encoder's, in its order). Raises EncoderRefused, one line: no such file, not a loadable encoder
    (`load_encoder`'s WeightsError), a camera the encoder was not trained on."""
    weights = encoder_file(path)
    try:
        sha256 = file_sha256(weights)
        model = load_encoder(path)
    except OSError as e:
        raise EncoderRefused(f"encoder {path}: {e.strerror or e} ({weights})") from None
    except WeightsError as e:
        raise EncoderRefused(f"encoder {path}: {e}") from None
    trained = model.config.cameras
    chosen = tuple(cameras) or trained
    foreign = [c for c in chosen if c not in trained]
    if foreign:
        raise EncoderRefused(f"encoder {path} was trained on {', '.join(trained)}, not on {', '.join(foreign)}")
    return PretrainedEncoder(model.encoder.eval().requires_grad_(False), model.config, chosen, sha256)
