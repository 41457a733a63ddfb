"""Atomic learner checkpoints: safetensors for every tensor, a JSON sidecar for the rest. Never pickle.

Layout under the checkpoint directory:

    ckpt-0000001000/tensors.safetensors    networks (online + target) and flattened Adam state
    ckpt-0000001000/meta.json              step, run id, policy version lineage, config, optimiser layout
    .tmp-ckpt-...                          a save in progress (or one killed mid-way), removed on load

A save writes both files into a fresh `.tmp-` directory, fsyncs them, renames the directory to its final
name in one `os.rename` and fsyncs the parent, so a reader sees a whole checkpoint or none; the oldest
complete checkpoints beyond `keep` are then deleted. `write_checkpoint_dir` and `remove_stale_saves` are that
discipline alone, shared with the online learner's checkpoints (learner.online_checkpoint).

    save_checkpoint("ckpt", learner)
    learner = load_latest_checkpoint("ckpt")     # None when there is none
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import safetensors.torch
import torch

from wire.agent_config import AgentConfig
from learner.learning import D4PGLearner
from wire.episode_file import fsync_dir

log = logging.getLogger(__name__)

TENSORS_FILE = "tensors.safetensors"
META_FILE = "meta.json"
_TMP_PREFIX = ".tmp-ckpt-"
_NAME = re.compile(r"^ckpt-(\d{10})$")
T = TypeVar("T")


def flatten_optimizer(prefix: str, optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state_dict -> tensors "<prefix>/<param index>/<key>" + the JSON-able rest."""
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, float] = {}
    for index, param_state in state["state"].items():
        for key, value in param_state.items():
            name = f"{prefix}/{index}/{key}"
            if isinstance(value, torch.Tensor):
                tensors[name] = value.detach().cpu().contiguous()
            else:
                scalars[name] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def unflatten_optimizer(prefix: str, tensors: dict[str, torch.Tensor], layout: dict) -> dict:
    state: dict[int, dict] = {}
    items = [(k, v) for k, v in tensors.items() if k.startswith(prefix + "/")]
    items += [(k, v) for k, v in layout["scalars"].items()]
    for name, value in items:
        _, index, key = name.rsplit("/", 2)
        state.setdefault(int(index), {})[key] = value
    return {"state": state, "param_groups": layout["param_groups"]}


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _publish(tmp: Path, final: Path) -> None:
    """Make a fully written checkpoint visible: one rename, then make the rename durable."""
    os.rename(tmp, final)
    fsync_dir(final.parent)


def checkpoints(directory: str | os.PathLike) -> list[Path]:
    """Complete checkpoints under `directory`, oldest first."""
    root = Path(directory)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and _NAME.match(p.name)]
    return sorted(found, key=lambda p: int(_NAME.match(p.name).group(1)))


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


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    return Path(directory) / f"ckpt-{step:010d}"


def write_checkpoint_dir(directory: str | os.PathLike, step: int, write: Callable[[Path], None], keep: int) -> Path:
    """The atomic save shared by the learners' checkpoints: `write(tmp)` fills a fresh `.tmp-ckpt-` directory,
    every file in it is fsynced, the directory is renamed to `ckpt-<step>` (replacing one of the same step) and
    the parent fsynced; then all but the newest `keep` complete checkpoints are deleted. Returns the final path."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    final = checkpoint_path(root, step)
    tmp = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=root))
    try:
        write(tmp)
        for path in sorted(tmp.iterdir()):
            _fsync_file(path)
        if final.exists():  # re-saving the same step: the new one wins
            shutil.rmtree(final)
        _publish(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in checkpoints(root)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def remove_stale_saves(directory: str | os.PathLike) -> None:
    """Delete half-written `.tmp-` saves (a save killed mid-way). Only while no save into `directory` runs."""
    for stale in Path(directory).glob(_TMP_PREFIX + "*"):
        log.info("removing half-written checkpoint %s", stale)
        shutil.rmtree(stale, ignore_errors=True)


def load_checkpoint(path: str | os.PathLike) -> D4PGLearner:
    """Rebuild a learner from one complete checkpoint directory."""
    path = Path(path)
    meta = json.loads((path / META_FILE).read_text())
    tensors = safetensors.torch.load_file(str(path / TENSORS_FILE))
    learner = D4PGLearner(AgentConfig.from_json_dict(meta["config"]), run_id=meta["run_id"])
    for prefix, module in learner.modules().items():
        own = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
        module.load_state_dict(own, strict=True)
    for prefix, optimizer in learner.optimizers().items():
        optimizer.load_state_dict(unflatten_optimizer(prefix, tensors, meta["optimizers"][prefix]))
    learner.steps = int(meta["step"])
    learner.lineage = list(meta["lineage"])
    return learner


def load_latest_checkpoint(directory: str | os.PathLike) -> D4PGLearner | None:
    """The newest checkpoint under `directory` that loads, or None; removes half-written `.tmp-` saves first.

    Only call this while no save into the same directory is running (the learner that owns it resumes).
    """
    return newest_readable(directory, load_checkpoint)


def newest_readable(directory: str | os.PathLike, read: Callable[[Path], T]) -> T | None:
    """`read` of the newest complete checkpoint under `directory` that reads, or None; half-written `.tmp-`
    saves are removed first and a damaged checkpoint falls back to the one before (both learners' loaders)."""
    root = Path(directory)
    if not root.is_dir():
        return None
    remove_stale_saves(root)
    for path in reversed(checkpoints(root)):
        try:
            return read(path)
        except Exception as exc:  # a damaged checkpoint: fall back to the one before
            log.warning("skipping unreadable checkpoint %s: %s", path, exc)
    return None
