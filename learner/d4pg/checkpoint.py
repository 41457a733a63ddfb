"""The D4PG learner's checkpoints, in the shared atomic layout of `learner.checkpoint`:

    ckpt-0000001000/tensors.safetensors    networks (online + target) and flattened Adam state
    ckpt-0000001000/meta.json              step, run id, policy version lineage, config, optimiser layout

An agent on a pre-trained vision encoder holds its frozen weights in each network (no Adam state: it does not
train) and its file's sha256 in the config (`image_encoder_sha256`).

    save_checkpoint("ckpt", learner)
    learner = load_latest_checkpoint("ckpt")     # None when there is none
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import safetensors.torch
import torch

from learner.checkpoint import (META_FILE, TENSORS_FILE, checkpoints, flatten_optimizer, newest_readable,
                                unflatten_optimizer, write_checkpoint_dir)
from learner.d4pg.config import AgentConfig
from learner.d4pg.learning import D4PGLearner
from learner.pve.networks import ImageEncoder

__all__ = ["checkpoints", "load_checkpoint", "load_latest_checkpoint", "save_checkpoint"]


def save_checkpoint(directory: str | os.PathLike, learner: D4PGLearner, keep: int = 3) -> Path:
    """Write the learner's state atomically as checkpoint `ckpt-<step>`; keep the newest `keep`. Returns its path.

    Appends the current policy version to the learner's lineage (unless it is already the last entry).
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    root = Path(directory)
    if not learner.lineage or learner.lineage[-1] != learner.policy_version:
        learner.lineage.append(learner.policy_version)

    tensors: dict[str, torch.Tensor] = {}
    for prefix, module in learner.modules().items():
        for name, value in module.state_dict().items():
            tensors[f"{prefix}/{name}"] = value.detach().cpu().contiguous()
    optimizer_layout = {}
    for prefix, optimizer in learner.optimizers().items():
        flat, layout = flatten_optimizer(prefix, optimizer)
        tensors.update(flat)
        optimizer_layout[prefix] = layout
    meta = {
        "format": "flywheel-learner-checkpoint/1",
        "step": learner.steps,
        "run_id": learner.run_id,
        "lineage": list(learner.lineage),
        "config": learner.config.to_json_dict(),
        "optimizers": optimizer_layout,
    }

    def write(tmp: Path) -> None:
        safetensors.torch.save_file(tensors, str(tmp / TENSORS_FILE))
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1))

    return write_checkpoint_dir(root, learner.steps, write, keep)


def load_checkpoint(path: str | os.PathLike) -> D4PGLearner:
    """Rebuild a learner from one complete checkpoint directory."""
    path = Path(path)
    meta = json.loads((path / META_FILE).read_text())
    tensors = safetensors.torch.load_file(str(path / TENSORS_FILE))
    config = AgentConfig.from_json_dict(meta["config"])
    learner = D4PGLearner(config, run_id=meta["run_id"], image_encoder=saved_image_encoder(config, tensors))
    for prefix, module in learner.modules().items():
        own = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
        module.load_state_dict(own, strict=True)
    for prefix, optimizer in learner.optimizers().items():
        optimizer.load_state_dict(unflatten_optimizer(prefix, tensors, meta["optimizers"][prefix]))
    learner.steps = int(meta["step"])
    learner.lineage = list(meta["lineage"])
    return learner


def saved_image_encoder(config: AgentConfig, tensors: dict[str, torch.Tensor]) -> ImageEncoder | None:
    """The frozen pre-trained encoder a checkpoint's networks read (its policy's copy; all four hold the same),
    None for an agent without one: a checkpoint alone rebuilds the learner. Which file it came from is the
    config's `image_encoder_sha256`."""
    if config.image_encoder is None:
        return None
    prefix = "policy/encoder.image_encoder."
    encoder = ImageEncoder(config.image_encoder)
    encoder.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}, strict=True)
    return encoder.eval().requires_grad_(False)


def load_latest_checkpoint(directory: str | os.PathLike) -> D4PGLearner | None:
    """The newest checkpoint under `directory` that loads, or None; removes half-written `.tmp-` saves first.

    Only call this while no save into the same directory is running (the learner that owns it resumes).
    """
    return newest_readable(directory, load_checkpoint)
