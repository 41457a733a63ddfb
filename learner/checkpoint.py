"""Atomic checkpoint directories, shared by both learner families: safetensors for every tensor, a JSON
sidecar for the rest. Never pickle.

Layout under the checkpoint directory:

    ckpt-0000001000/tensors.safetensors    networks (online + target) and flattened Adam state
    ckpt-0000001000/meta.json              step, run id, policy version lineage, config, optimiser layout
    .tmp-ckpt-...                          a save in progress (or one killed mid-way), removed on load

A save writes both files into a fresh `.tmp-` directory, fsyncs them, renames the directory to its final
name in one `os.rename` and fsyncs the parent, so a reader sees a whole checkpoint or none; the oldest
complete checkpoints beyond `keep` are then deleted. `write_checkpoint_dir`, `newest_readable` and the
optimiser (un)flattening are that discipline alone; what goes into the files is each family's:
`learner.d4pg.checkpoint` (the D4PG learner) and `learner.online.checkpoint` (the online trainers).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import torch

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
