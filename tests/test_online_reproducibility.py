"""Run-for-run reproducibility of the in-process online loop (issue 18, item 2): same seed, same curve.

Every source of randomness in `OnlineLoop` is seeded by `config.seed`: the networks' initialisation and
the torch generator SAC's actor samples from (`torch.manual_seed` at construction and at `run`), the
numpy generator of replay sampling, random interactions, DDPG's exploration noise and SAC-BC's resets
to demonstration states (`OnlineTrainer.rng`), and the cage's and experts' per-episode seeds. Only the
wall-clock fields (`wall_s`, `updates_per_s`) differ between runs; they are left out of the comparisons.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from learner.online.cage import cage_task
from learner.online.config import method_config
from learner.online.loop import OnlineLoop

TINY = dict(num_initial_demos=2, random_interactions=100, pretrain_updates=5, batch_size=16, hidden_dims=(16, 16),
            replay_ratio=4.0, replay_capacity=20_000, success_window=4)
"""4 env steps per update: 60 updates are ~3 agent episodes of reach after the demos and random steps."""
UPDATES = 60




def _curve(history) -> list[dict]:
    return [{k: v for k, v in dataclasses.asdict(h).items() if k != "wall_s"} for h in history]


def _run(method: str, seed: int, **overrides) -> dict:
    """One short run; everything it produced: the curve, every update's losses, the buffers, the networks."""
    loop = OnlineLoop(method_config(method, seed=seed, **TINY, **overrides), cage_task("reach"))
    losses = []
    update = loop.update

    def recording_update():
        metrics = update()
        losses.append([metrics["critic_loss"], metrics["actor_loss"], metrics["bc_loss"], *metrics["td_errors"]])
        return metrics

    loop.update = recording_update
    summary = loop.run(UPDATES)
    buffers = {"agent": loop.agent_buffer, "demo": loop.demo_buffer}
    stored = {f"{name}.{field}": getattr(b, field)[: len(b)].copy() for name, b in buffers.items()
              for field in ("obs", "action", "env_reward", "bonus", "is_demo")}
    stored.update({f"{name}.priorities": b.tree.get(np.arange(len(b))) for name, b in buffers.items()})
    learner = loop.learner
    modules = {"actor": learner.actor, "critics": learner.critics, "target_critics": learner.target_critics,
               "target_actor": learner.target_actor, "value": learner.value, "target_value": learner.target_value}
    params = {f"{m}.{k}": v.detach().clone() for m, module in modules.items() if module is not None
              for k, v in module.state_dict().items()}
    return {"curve": _curve(summary.history), "losses": np.array(losses), "stored": stored, "params": params,
            "counts": (summary.updates, summary.env_steps, summary.demo_episodes, summary.demo_transitions)}


def _same(a: dict, b: dict) -> bool:
    return (a["curve"] == b["curve"] and a["counts"] == b["counts"] and np.array_equal(a["losses"], b["losses"])
            and a["stored"].keys() == b["stored"].keys()
            and all(np.array_equal(a["stored"][k], b["stored"][k]) for k in a["stored"])
            and a["params"].keys() == b["params"].keys()
            and all(torch.equal(a["params"][k], b["params"][k]) for k in a["params"]))


def test_reproducible_sac_stir2_same_seed_same_curve_another_seed_another(one_torch_thread):
    # SAC explores by sampling its actor (the torch generator); STIR2 uses every loss and PER
    first = _run("sac-stir2", seed=0)
    other = _run("sac-stir2", seed=1)   # in between: nothing of a run may carry over into the next
    again = _run("sac-stir2", seed=0)
    assert first["counts"][0] == UPDATES and len(first["curve"]) >= 2 and first["curve"][-1]["critic_loss"] is not None
    assert _same(first, again)
    assert not np.array_equal(first["stored"]["agent.action"], other["stored"]["agent.action"][: len(first["stored"]["agent.action"])])
    assert not np.array_equal(first["losses"], other["losses"])


def test_reproducible_ddpg_bc_resets_to_demos_and_noise(one_torch_thread):
    # DDPG explores with numpy noise; SAC-BC's separate demo buffer and resets to demo states draw from the rng
    first = _run("ddpg-bc", seed=0, reset_to_demo_fraction=0.5)
    again = _run("ddpg-bc", seed=0, reset_to_demo_fraction=0.5)
    assert first["stored"]["demo.is_demo"].all() and not first["stored"]["agent.is_demo"].any()
    assert _same(first, again)


def _cli_run(tmp_path, name: str, hash_seed: str) -> dict:
    out = tmp_path / name
    command = [sys.executable, "-m", "deploy.cli", "online", "run", "--task", "reach", "--method", "sac-stir2",
               "--seed", "0", "--updates", str(UPDATES), "--out", str(out)]
    command += [arg for k, v in TINY.items() for arg in ("--set", f"{k}={json.dumps(list(v) if isinstance(v, tuple) else v)}")]
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    subprocess.run(command, check=True, env=env, capture_output=True, timeout=240)
    doc = json.loads((out / "reach__sac-stir2__s0.json").read_text())
    for h in doc["summary"]["history"]:
        del h["wall_s"]
    return {k: v for k, v in doc["summary"].items() if k not in ("wall_s", "updates_per_s")}


@pytest.mark.slow
def test_reproducible_the_same_command_twice_gives_the_same_curve(tmp_path, one_torch_thread):
    # two processes (different string-hash seeds) of `flywheel online run`, and this process's loop
    first, second = _cli_run(tmp_path, "a", "1"), _cli_run(tmp_path, "b", "2")
    assert first["updates"] == UPDATES and first["history"] and first["history"][-1]["critic_loss"] is not None
    assert first == second
    assert first["history"] == _run("sac-stir2", seed=0)["curve"]
