"""Atomic checkpoints of the online learner (`OnlineTrainer`): safetensors for every tensor, JSON for the rest.

    save_online_checkpoint("ckpt", trainer, identity, service_state, run_id="...")   # ckpt/ckpt-<updates>
    checkpoint = load_latest_online_checkpoint("ckpt", identity)    # None when there is none
    restore_trainer(trainer, checkpoint)                            # networks, optimisers, R2, counters

Layout (the save discipline of `learner.checkpoint`, whose `write_checkpoint_dir` it uses):

    ckpt-0000000500/tensors.safetensors   actor, critic(s), targets, SAIL's value nets, the pixel agent's
                                          encoder and its target, Adam states, SAC's log alpha, the frozen
                                          normaliser (obs_mean, obs_std), torch's RNG
    ckpt-0000000500/meta.json             format, run id, identity (config), trainer counters, R2's state,
                                          the service's state (versions, replay-ratio accounting, NES watermark)

The replay buffers are not saved: the service refills them from NES, which holds every episode durably.
`identity` is what must not change across a restart (the method config, task, policy name, dimensions):
a checkpoint written under another one raises `CheckpointMismatch` instead of being loaded.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch
from torch import nn

from learner.checkpoint import flatten_optimizer, newest_readable, unflatten_optimizer, write_checkpoint_dir
from learner.online.trainer import OnlineTrainer


FORMAT = "flywheel-online-checkpoint/1"
TENSORS_FILE = "tensors.safetensors"
META_FILE = "meta.json"
KEEP = 2
"""Complete checkpoints kept: the newest and the one before, the fallback if the newest is damaged."""


class CheckpointMismatch(ValueError):
    """The checkpoint was written for another config than the one the service runs now."""


@dataclass
class OnlineCheckpoint:
    path: Path
    meta: dict
    tensors: dict[str, torch.Tensor]

    @property
    def updates(self) -> int:
        return int(self.meta["trainer"]["updates"])

    @property
    def service(self) -> dict:
        return self.meta["service"]


def _modules(trainer: OnlineTrainer) -> dict[str, nn.Module]:
    learner = trainer.learner
    found = {"actor": learner.actor, "critics": learner.critics, "target_critics": learner.target_critics,
             "target_actor": learner.target_actor}
    if learner.value is not None:
        found.update(value=learner.value, target_value=learner.target_value)
    if getattr(learner, "encoder", None) is not None:  # the end-to-end pixel agent's, trained with the critics
        found.update(encoder=learner.encoder, target_encoder=learner.target_encoder)
    return found


def _optimizers(trainer: OnlineTrainer) -> dict[str, torch.optim.Optimizer]:
    learner = trainer.learner
    found = {"actor_opt": learner.actor_opt, "critic_opt": learner.critic_opt}
    if learner.sac:
        found["alpha_opt"] = learner.alpha_opt
    if learner.value is not None:
        found["value_opt"] = learner.value_opt
    return found


def trainer_tensors(trainer: OnlineTrainer) -> tuple[dict[str, torch.Tensor], dict]:
    """Every tensor of the trainer's learner as "<module>/<name>" and flattened optimiser states, plus the
    optimisers' JSON-able layout."""
    learner = trainer.learner
    tensors: dict[str, torch.Tensor] = {}
    for prefix, module in _modules(trainer).items():
        for name, value in module.state_dict().items():
            tensors[f"{prefix}/{name}"] = value.detach().cpu().contiguous()
    layouts = {}
    for prefix, optimizer in _optimizers(trainer).items():
        flat, layouts[prefix] = flatten_optimizer(prefix, optimizer)
        tensors.update(flat)
    tensors["normaliser/obs_mean"] = learner.obs_mean.detach().clone().contiguous()
    tensors["normaliser/obs_std"] = learner.obs_std.detach().clone().contiguous()
    if learner.sac:
        tensors["log_alpha"] = learner.log_alpha.detach().clone().reshape(1)
    tensors["rng/torch"] = torch.get_rng_state()
    return tensors, layouts


def _trainer_meta(trainer: OnlineTrainer) -> dict:
    s = trainer.schedule
    return {"updates": trainer.summary.updates, "learner_steps": trainer.learner.steps,
            "r2": {"bonus": float(s.bonus), "best_success": float(s.best_success), "best_at": s.best_at,
                   "decay_start": s.decay_start},
            "successes": [bool(x) for x in trainer.successes], "rng": trainer.rng.bit_generator.state}


def save_online_checkpoint(directory: str | os.PathLike, trainer: OnlineTrainer, identity: dict, service: dict,
                           run_id: str, keep: int = KEEP) -> Path:
    """Write `trainer` and the service's JSON-able `service` state as `ckpt-<updates>`, atomically; keep `keep`."""
    tensors, layouts = trainer_tensors(trainer)
    meta = {"format": FORMAT, "run_id": run_id, "identity": identity, "trainer": _trainer_meta(trainer),
            "service": service, "optimizers": layouts}

    def write(tmp: Path) -> None:
        safetensors.torch.save_file(tensors, str(tmp / TENSORS_FILE))
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1))

    return write_checkpoint_dir(directory, trainer.summary.updates, write, keep)


def read_online_checkpoint(path: str | os.PathLike) -> OnlineCheckpoint:
    """One checkpoint directory, both files read whole (raises on a missing, truncated or foreign one)."""
    path = Path(path)
    meta = json.loads((path / META_FILE).read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not an online learner checkpoint (format {meta.get('format')!r})")
    return OnlineCheckpoint(path, meta, safetensors.torch.load_file(str(path / TENSORS_FILE)))


def _normalised(value):
    return json.loads(json.dumps(value))  # tuples -> lists, as the sidecar holds them


def check_identity(checkpoint: OnlineCheckpoint, identity: dict) -> None:
    """Raise `CheckpointMismatch` naming every field where the checkpoint's identity differs from `identity`."""
    saved, now = checkpoint.meta["identity"], _normalised(identity)
    diffs = []
    for key in sorted(set(saved) | set(now)):
        if isinstance(saved.get(key), dict) and isinstance(now.get(key), dict):
            inner = sorted(set(saved[key]) | set(now[key]))
            diffs += [(f"{key}.{k}", saved[key].get(k), now[key].get(k))
                      for k in inner if saved[key].get(k) != now[key].get(k)]
        elif saved.get(key) != now.get(key):
            diffs.append((key, saved.get(key), now.get(key)))
    if diffs:
        listed = "; ".join(f"{name}: checkpoint {a!r}, now {b!r}" for name, a, b in diffs)
        raise CheckpointMismatch(f"checkpoint {checkpoint.path} was written with another config ({listed}); "
                                 "run with the same settings, or point --checkpoint-dir elsewhere")


def load_latest_online_checkpoint(directory: str | os.PathLike, identity: dict) -> OnlineCheckpoint | None:
    """The newest complete checkpoint under `directory` that reads whole, or None; half-written `.tmp-` saves
    are removed first and a damaged checkpoint falls back to the one before. Raises `CheckpointMismatch` if the
    one found was written for another `identity`. Only while no save into `directory` runs (its owner starting)."""
    checkpoint = newest_readable(directory, read_online_checkpoint)
    if checkpoint is not None:
        check_identity(checkpoint, identity)
    return checkpoint


def restore_trainer(trainer: OnlineTrainer, checkpoint: OnlineCheckpoint) -> None:
    """Put the checkpoint's networks, optimisers, normaliser, R2 state, counters and RNGs into `trainer`
    (built with the same config). Its buffers stay as they are: the caller refills them."""
    tensors, learner = checkpoint.tensors, trainer.learner
    for prefix, module in _modules(trainer).items():
        own = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
        module.load_state_dict(own, strict=True)
    for prefix, optimizer in _optimizers(trainer).items():
        optimizer.load_state_dict(unflatten_optimizer(prefix, tensors, checkpoint.meta["optimizers"][prefix]))
    learner.obs_mean = tensors["normaliser/obs_mean"].clone()
    learner.obs_std = tensors["normaliser/obs_std"].clone()
    if learner.sac:
        with torch.no_grad():
            learner.log_alpha.copy_(tensors["log_alpha"].reshape(()))
    torch.set_rng_state(tensors["rng/torch"])
    meta = checkpoint.meta["trainer"]
    trainer.summary.updates = int(meta["updates"])
    learner.steps = int(meta["learner_steps"])
    r2 = meta["r2"]
    s = trainer.schedule
    s.bonus, s.best_success = float(r2["bonus"]), float(r2["best_success"])
    s.best_at, s.decay_start = r2["best_at"], r2["decay_start"]
    trainer.successes.clear()
    trainer.successes.extend(bool(x) for x in meta["successes"])
    trainer.rng.bit_generator.state = meta["rng"]
