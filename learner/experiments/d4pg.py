"""Batch-RL results (Table II): train offline from a store, evaluate on the normal / hard / unseen sets.

    python -m learner.experiments.d4pg train --data-dir /tmp/fw/store --task lift_green --ablation full --out runs/full-s0
    python -m learner.experiments.d4pg plot --out docs/images/learner_lift_green.png runs/full-s0 runs/task_only-s0 ...
    python -m learner.experiments.d4pg table runs/*                       # a Markdown table like Table II
    python -m learner.experiments.d4pg action-gap --data-dir /tmp/fw/store runs/full-s0   # Q(data) - Q(other actions)

`train` reads the store only: batches come from the real `FixedRatioSampler` run in this process on
the store's SQLite metadata and MCAP files (the same sampling code the batch server runs; in-process
only to skip the bus, which `flywheel bench learner` measures separately), go through the learner's
own adapter (`learner.d4pg.data.to_learner_batch`) and `D4PGLearner.step`. There is no interaction with
the cage during training. Every `--eval-every` updates, and at the end, the policy is evaluated in
the cage: its weights go through the same safetensors bytes and checks as an `agent:<name>` actor
(`actors.policies.agent.policy_from_weights`), and act through `AgentPolicy.act`, on the evaluation
sets' 10 fixed conditions each (in process, not streamed to NES). Writes to `--out`:
  metrics.json   settings, store contents, the learning curve, final success per set, timings
  curve.png      success on the normal set and Q of the data and of the policy against learner updates
                 (learner.experiments.plots, with axes and a legend)
  checkpoint/    the final learner checkpoint (learner.d4pg.checkpoint)
  policy.safetensors  the final policy as the learner broadcasts it (its config, BC weight included, in
                 the metadata): `flywheel run-episodes --policy file:<run>/policy.safetensors` runs it

Ablations (Table II, docs/LEARNER.md): `full` (75% all of NES / 25% the task's episodes, categorical
critic), `task_only` (only the task's own non-random_watcher episodes), `no_random_watcher` (every task,
no random_watcher episodes), `scalar_critic` (the non-distributional critic).

This is a script, not library code: it imports storage_service/ (the sampler) and actors/ (the cage and
the agent policy); its figures come from learner.experiments.plots.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from learner.d4pg.checkpoint import save_checkpoint
from learner.d4pg.data import to_learner_batch
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.weights import policy_to_safetensors
from learner.d4pg.config import AgentConfig
from learner.d4pg.networks import state_vector
from wire.cli import add_deprecated_spelling

log = logging.getLogger("learner.experiments.d4pg")

ABLATIONS = ("full", "task_only", "no_random_watcher", "scalar_critic")
EVAL_SETS = ("normal", "hard", "unseen")
NO_RANDOM_WATCHER = "episode_type <> 'random_watcher'"


# ---------------------------------------------------------------------------------------------
# settings


@dataclass(frozen=True)
class RunSettings:
    """One training run's knobs (every field is recorded in metrics.json)."""

    task: str = "lift_green"
    """Target task: its episodes are the task subset and its reward model gives the rewards."""
    ablation: str = "full"
    """One of ABLATIONS."""
    reward_source: str = ""
    """Sampler reward source; "" = annotation:<task>:latest (the learned reward model)."""
    steps: int = 10_000
    """Learner updates."""
    batch_size: int = 32
    sequence_length: int = 20
    n_step: int = 5
    discount: float = 0.99
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    target_update_period: int = 100
    v_min: float = 0.0
    v_max: float = 100.0
    recurrent: bool = False
    """Feed-forward by default on CPU (the paper's LSTMs unroll step by step: slower per update)."""
    torso_dim: int = 256
    """Width of the actor's and critic's torso layer (AgentConfig.torso_dim; paper 256)."""
    core_dim: int = 256
    """Width of the two core layers (AgentConfig.core_dim; paper: LSTMs of 256)."""
    normalise_inputs: bool = False
    """Standardise the state inputs by statistics of the store's batches (AgentConfig.normalise_inputs)."""
    bc_alpha: float = 0.0
    """0: the paper's DPG actor; > 0: TD3+BC's actor regulariser (AgentConfig.bc_alpha), outside the paper."""
    bc_q_filter: bool = False
    """With bc_alpha > 0: clone only the data's actions the critic rates above the policy's (AgentConfig.bc_q_filter)."""
    bc_return_filter: bool = False
    """With bc_alpha > 0: clone only the data's actions whose n-step return beats V'(x) (AgentConfig.bc_return_filter)."""
    bc_task_rows: bool = False
    """With bc_alpha > 0: clone only each batch's task-subset rows; the critic learns from all rows
    (AgentConfig.bc_task_rows)."""
    cql_alpha: float = 0.0
    """0: the paper's critic; > 0: CQL(H)'s conservative penalty with this weight (AgentConfig.cql_alpha), outside the paper."""
    state_inputs: str = "raw"
    """"raw" or "relative" (AgentConfig.state_inputs): object positions relative to the pinch, no wrist wrench."""
    held_actions: str = ""
    """Comma-separated action indices the policy holds at 0 (AgentConfig.held_actions), e.g. "3,4"."""
    dqda_clip: float = 0.0
    """0: off; > 0: dQ/da clipped elementwise to [-C, C] on its way into the policy (AgentConfig.dqda_clip, Acme's)."""
    layer_norm_torso: bool = False
    """Torsos linear -> layer norm -> tanh (AgentConfig.layer_norm_torso, Acme's); False: linear -> ReLU."""
    policy_head_init_scale: float = 0.0
    """0: PyTorch's init; > 0: the policy head's weights U(-s, s), bias 0 (AgentConfig.policy_head_init_scale, Acme's)."""
    task_share: float = 0.25
    safety_terminal: bool = False
    """The env's safety cut as a failure (discount 0 at its last step; SamplerConfig.safety_terminal)."""
    all_filter: str = ""
    """SQL condition of the "all" subset instead of the ablation's ("": the ablation's); for data studies."""
    task_filter: str = ""
    """SQL condition of the task subset instead of the ablation's ("": the ablation's)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {ABLATIONS}, got {self.ablation!r}")
        if self.steps < 1:
            raise ValueError("steps must be >= 1")

    @property
    def rewards(self) -> str:
        return self.reward_source or f"annotation:{self.task}:latest"


def subset_filters(ablation: str, task: str) -> tuple[str, str]:
    """(all_filter, task_filter) SQL conditions of an ablation's two sampler subsets.

    task_only: both subsets are the task's own episodes without random_watcher ones (the watcher is
    task-agnostic: our actors merely stamp it with the scene's task), so every row is "lifting data".
    no_random_watcher: every task's episodes, random_watcher excluded from both subsets.
    """
    task_filter = f"task = '{task}' AND complete"
    if ablation == "task_only":
        only = f"{task_filter} AND {NO_RANDOM_WATCHER}"
        return only, only
    if ablation == "no_random_watcher":
        return f"complete AND {NO_RANDOM_WATCHER}", f"{task_filter} AND {NO_RANDOM_WATCHER}"
    if ablation in ("full", "scalar_critic"):
        return "complete", task_filter
    raise ValueError(f"unknown ablation {ablation!r}")


def agent_config_for(s: RunSettings) -> AgentConfig:
    """The state-variant agent of a run; only `scalar_critic` changes the critic."""
    return AgentConfig(variant="state", recurrent=s.recurrent, distributional=s.ablation != "scalar_critic",
                       batch_size=s.batch_size, sequence_length=s.sequence_length, n_step=s.n_step,
                       discount=s.discount, actor_lr=s.actor_lr, critic_lr=s.critic_lr,
                       target_update_period=s.target_update_period, v_min=s.v_min, v_max=s.v_max,
                       torso_dim=s.torso_dim, core_dim=s.core_dim, bc_alpha=s.bc_alpha, bc_q_filter=s.bc_q_filter,
                       bc_return_filter=s.bc_return_filter, bc_task_rows=s.bc_task_rows, cql_alpha=s.cql_alpha,
                       normalise_inputs=s.normalise_inputs, dqda_clip=s.dqda_clip, layer_norm_torso=s.layer_norm_torso,
                       policy_head_init_scale=s.policy_head_init_scale,
                       state_inputs=s.state_inputs, held_actions=tuple(int(i) for i in s.held_actions.split(",") if i.strip()))


def sampler_config_for(s: RunSettings):
    from storage_service.sampler import SamplerConfig

    all_filter, task_filter = subset_filters(s.ablation, s.task)
    all_filter, task_filter = s.all_filter or all_filter, s.task_filter or task_filter
    return SamplerConfig(task_filter=task_filter, all_filter=all_filter, task_share=s.task_share,
                         batch_size=s.batch_size, sequence_length=s.sequence_length, reward_source=s.rewards,
                         streams=("proprio", "privileged"), refresh_every_s=86_400.0, cache_episodes=100_000,
                         seed=s.seed, safety_terminal=s.safety_terminal)


# ---------------------------------------------------------------------------------------------
# evaluation in the cage, through the agent actor's own policy code


def eval_policy(learner: D4PGLearner, name: str = "experiment", exploration_noise: float = 0.0):
    """The learner's policy as an `agent:` actor would run it: safetensors bytes -> checks -> Policy
    (with `--exploration-noise` sigma, as the loop's collecting actors run it)."""
    from actors.policies.agent import AgentPolicy
    from wire.messages import PolicyWeights

    weights = PolicyWeights.from_bytes(name, max(1, learner.steps), learner.steps, policy_to_safetensors(learner))
    return AgentPolicy.from_weights(weights, exploration_noise)  # without a bus: the same reset() and act()


def evaluate_sets(learner: D4PGLearner, task: str, sets: Sequence[str], repeats: int = 1,
                  conditions: int = 10) -> dict[str, dict]:
    """Success on each evaluation set: its first `conditions` (all 10) fixed conditions, `repeats` seeds
    each, episode i on condition i mod 10 with seed i (as `flywheel eval`)."""
    from actors.cage import CageEnv
    from actors.runner import run_episode
    from wire.messages import EpisodeEnd, StepBatch

    policy = eval_policy(learner)
    out = {}
    for condition in sets:
        env = CageEnv(task=task, cameras=(), condition=condition)
        successes, progress, ends = [], [], collections.Counter()
        try:
            for index in range(conditions * repeats):
                peak = 0.0
                for msg in run_episode(env, policy, actor_id="experiment", seed=index, condition=condition,
                                       reset_options={"eval_set": condition, "index": index % conditions}):
                    if isinstance(msg, StepBatch):
                        peak = max(peak, float(np.nanmax(msg.progress)))
                    if isinstance(msg, EpisodeEnd):
                        successes.append(bool(msg.env_success))
                        progress.append(round(peak, 3))
                        ends[str(msg.end_reason)] += 1
        finally:
            env.close()
        out[condition] = {"success": sum(successes) / len(successes), "episodes": len(successes),
                          "per_episode": [int(x) for x in successes], "peak_progress": progress,
                          "end_reasons": dict(sorted(ends.items()))}
    return out


# ---------------------------------------------------------------------------------------------
# metrics, curves, tables (pure)


def input_statistics(batches: Sequence[Mapping], state_inputs: str = "raw",
                     min_std: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (state_dim,) of the state input vector over the real steps (mask 1) of learner batches.

    A feature that never varies (an absent object's slot) gets std 1, so it passes through unscaled.
    """
    rows = [state_vector(torch.as_tensor(b["observation"]["proprio"]), torch.as_tensor(b["observation"]["privileged"]),
                         state_inputs).numpy()[b["mask"] > 0] for b in batches]
    values = np.concatenate(rows).astype(np.float64)
    std = values.std(axis=0)
    return values.mean(axis=0).astype(np.float32), np.where(std < min_std, 1.0, std).astype(np.float32)


def mean_metrics(history: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """The mean of each learner metric over a window of steps ({} for an empty window)."""
    if not history:
        return {}
    return {k: float(np.mean([h[k] for h in history])) for k in history[0] if k != "steps"}


def run_label(run: Mapping) -> str:
    """How a run is named in a plot's legend: its ablation and seed ('full s0')."""
    return f"{run['settings']['ablation']} s{run['settings']['seed']}"


def plot_runs(path: Path, runs: Sequence[Mapping], labels: Sequence[str] | None = None) -> None:
    """The learning curves of metrics.json dicts in one PNG (`learner.experiments.plots.d4pg_curves_figure`)."""
    from learner.experiments.plots import d4pg_curves_figure
    from reward_service.plots import save_png

    labels = list(labels) if labels is not None else [run_label(r) for r in runs]
    task = ", ".join(sorted({r["settings"]["task"] for r in runs}))
    fig = d4pg_curves_figure([r["curve"] for r in runs], labels, max(r["settings"]["steps"] for r in runs),
                             runs[0]["settings"]["v_max"], title=f"D4PG offline, {task}")
    save_png(fig, path)


def summarise_runs(runs: Sequence[Mapping]) -> list[dict]:
    """Rows of a Table II: per (task, ablation), mean final success per set over seeds, with the seeds.

    Runs are metrics.json dicts ({"settings": {...}, "final": {set: {"success": x}}, "timings_s": {...}}).
    Rows keep the order of ABLATIONS; within a task, seeds ascend.
    """
    groups: dict[tuple[str, str], list[Mapping]] = {}
    for run in runs:
        s = run["settings"]
        groups.setdefault((s["task"], s["ablation"]), []).append(run)
    rows = []
    for (task, ablation), members in sorted(groups.items(), key=lambda kv: (kv[0][0], ABLATIONS.index(kv[0][1]))):
        members = sorted(members, key=lambda r: r["settings"]["seed"])
        row = {"task": task, "ablation": ablation, "seeds": [m["settings"]["seed"] for m in members],
               "steps": sorted({m["settings"]["steps"] for m in members}),
               "train_s": float(np.mean([m["timings_s"]["train"] for m in members]))}
        for name in EVAL_SETS:
            values = [m["final"][name]["success"] for m in members if name in m["final"]]
            row[name] = float(np.mean(values)) if values else None
            row[f"{name}_each"] = values
            peaks = [p for m in members for p in m["final"].get(name, {}).get("peak_progress", [])]
            row[f"{name}_progress"] = float(np.mean(peaks)) if peaks else None
        rows.append(row)
    return rows


def table_markdown(rows: Sequence[Mapping]) -> str:
    """`summarise_runs` rows as Markdown: mean success (and each seed's) per set, and the mean over
    episodes of each episode's highest task progress (how far the policy got, success or not)."""
    def cell(row, name):
        if row[name] is None:
            return "-"
        each = row[f"{name}_each"]
        return f"{row[name]:.0%}" + (f" ({', '.join(f'{v:.0%}' for v in each)})" if len(each) > 1 else "")

    def progress(row):
        values = [row.get(f"{name}_progress") for name in EVAL_SETS]
        return " / ".join("-" if v is None else f"{v:.2f}" for v in values)

    lines = ["| task | agent | normal | hard | unseen | mean peak progress n / h / u | seeds | updates | train wall time |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row['task']} | {row['ablation']} | {cell(row, 'normal')} | {cell(row, 'hard')} | "
                     f"{cell(row, 'unseen')} | {progress(row)} | {', '.join(map(str, row['seeds']))} | "
                     f"{', '.join(map(str, row['steps']))} | {row['train_s'] / 60:.1f} min |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# the run


def store_contents(metadata) -> list[list]:
    rows = metadata.query("SELECT task, episode_type, count(*), sum(num_steps), round(avg(env_success), 3) "
                          "FROM episodes WHERE complete GROUP BY 1, 2 ORDER BY 1, 2").rows
    return [list(r) for r in rows]


def train(s: RunSettings, data_dir: Path, out: Path, eval_every: int, eval_repeats: int = 1,
          eval_conditions: int = 10) -> dict:
    """Train offline from the store, evaluating as it goes; writes metrics.json, curve.png, checkpoint/."""
    from storage_service.metadata import open_metadata
    from storage_service.sampler import FixedRatioSampler

    torch.set_num_threads(1)  # a small MLP on a shared 2-core machine
    out.mkdir(parents=True, exist_ok=True)
    metadata = open_metadata(None, data_dir)
    sampler_config = sampler_config_for(s)
    sampler = FixedRatioSampler(metadata, data_dir, sampler_config)
    config = agent_config_for(s)
    learner = D4PGLearner(config, seed=s.seed, run_id=f"{s.task}-{s.ablation}-s{s.seed}")
    if config.normalise_inputs:  # statistics of 20 batches of this run's own sampler (its data, its seed)
        learner.set_input_normalisation(*map(torch.from_numpy, input_statistics(
            [to_learner_batch(sampler.sample()) for _ in range(20)], config.state_inputs)))
    curve, window, timings = [], [], {"train": 0.0, "eval": 0.0}
    cpu_began, began = time.process_time(), time.perf_counter()

    def evaluate_point() -> None:
        t = time.perf_counter()
        result = evaluate_sets(learner, s.task, ("normal",), conditions=eval_conditions)
        timings["eval"] += time.perf_counter() - t
        point = {"step": learner.steps, "normal": result["normal"]["success"],
                 "normal_peak_progress": float(np.mean(result["normal"]["peak_progress"])), **mean_metrics(window)}
        curve.append(point)
        window.clear()
        log.info("step %d: normal %.0f%% (peak progress %.2f), q_data %.1f, q_policy %.1f, critic loss %.3f", learner.steps,
                 100 * point["normal"], point["normal_peak_progress"], point.get("q_mean", float("nan")), point.get("q_policy_mean", float("nan")),
                 point.get("critic_loss", float("nan")))

    evaluate_point()  # the untrained policy
    for _ in range(s.steps):
        t = time.perf_counter()
        window.append(learner.step(to_learner_batch(sampler.sample())))
        timings["train"] += time.perf_counter() - t
        if learner.steps % eval_every == 0 or learner.steps == s.steps:
            evaluate_point()
    t = time.perf_counter()
    final = evaluate_sets(learner, s.task, EVAL_SETS, repeats=eval_repeats, conditions=eval_conditions)
    timings["eval"] += time.perf_counter() - t
    save_checkpoint(out / "checkpoint", learner, keep=1)
    (out / "policy.safetensors").write_bytes(policy_to_safetensors(learner))
    summary = {
        "command": " ".join(["python -m learner.experiments.d4pg", *sys.argv[1:]]),
        "settings": asdict(s),
        "agent_config": config.to_json_dict(),
        "sampler_config": {f.name: getattr(sampler_config, f.name) for f in fields(sampler_config)},
        "store": {"data_dir": str(data_dir), "contents": store_contents(metadata),
                  "sampler_stats": dict(sampler.stats)},
        "curve": curve,
        "final": final,
        "timings_s": {"train": round(timings["train"], 1), "eval": round(timings["eval"], 1),
                      "wall": round(time.perf_counter() - began, 1), "cpu": round(time.process_time() - cpu_began, 1)},
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "python": platform.python_version(), "torch": torch.__version__},
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_runs(out / "curve.png", [summary])
    return summary


def print_rollout(run: Path, condition: str, index: int, every: int) -> None:
    """Pinch point, green object, action and progress every `every` steps of one evaluation episode."""
    from actors.cage import CageEnv
    from actors.cage.env import unpack_privileged, unpack_proprio
    from learner.d4pg.checkpoint import load_latest_checkpoint

    torch.set_num_threads(1)
    learner = load_latest_checkpoint(run / "checkpoint")
    if learner is None:
        raise SystemExit(f"no checkpoint in {run / 'checkpoint'}")
    settings = json.loads((run / "metrics.json").read_text())["settings"]
    policy = eval_policy(learner)
    env = CageEnv(task=settings["task"], cameras=(), condition=condition)
    obs, info = env.reset(seed=index, options={"eval_set": condition, "index": index})
    policy.reset(index)
    for t in range(1000):
        action = policy.act(obs)
        if t % every == 0:
            pinch, green = unpack_proprio(obs["proprio"])["pinch_pos"], unpack_privileged(obs["privileged"])["green_pos"]
            print(f"{t:4d} pinch {np.round(pinch, 3)} green {np.round(green, 3)} action {np.round(action, 2)} "
                  f"progress {info['progress']:.2f}")
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    print(f"episode success: {info['episode_success']}")
    env.close()


def action_gaps(learner: D4PGLearner, batches: Sequence[Mapping], uniform: int = 8, seed: int = 0) -> dict[str, float]:
    """How much a trained critic cares about the action, on the real steps of learner batches.

    gap_uniform: Q(x, a_data) - the mean Q(x, a) of `uniform` uniform actions; gap_policy: Q(x, a_data) -
    Q(x, pi(x)). A critic whose gaps are tiny next to its Q gives DPG no direction (docs/LEARNER.md).
    """
    gen = torch.Generator().manual_seed(seed)
    learner.critic.eval()
    learner.policy.eval()
    q_data, gap_uniform, gap_policy = [], [], []
    with torch.no_grad():
        for b in batches:
            obs = {k: torch.as_tensor(v) for k, v in b["observation"].items()}
            action = torch.as_tensor(b["action"], dtype=torch.float32)
            real = torch.as_tensor(b["mask"]) > 0
            q = learner._q(learner.critic(obs, action))
            q_uniform = torch.stack([learner._q(learner.critic(
                obs, action, eval_actions=torch.rand(action.shape, generator=gen) * 2 - 1)) for _ in range(uniform)]).mean(0)
            q_policy = learner._q(learner.critic(obs, action, eval_actions=learner.policy(obs)))
            q_data.append(q[real])
            gap_uniform.append((q - q_uniform)[real])
            gap_policy.append((q - q_policy)[real])
    q, gu, gp = torch.cat(q_data), torch.cat(gap_uniform), torch.cat(gap_policy)
    return {"q_data": float(q.mean()), "gap_uniform": float(gu.mean()), "gap_uniform_positive": float((gu > 0).float().mean()),
            "gap_policy": float(gp.mean()), "gap_policy_positive": float((gp > 0).float().mean()), "steps": int(q.numel())}


def print_action_gaps(runs: Sequence[Path], data_dir: Path, batches: int, seed: int) -> None:
    """action_gaps of each run's final checkpoint on `batches` batches of its task's demonstrations."""
    from learner.d4pg.checkpoint import load_latest_checkpoint
    from storage_service.metadata import open_metadata
    from storage_service.sampler import FixedRatioSampler

    torch.set_num_threads(1)
    for run in runs:
        learner = load_latest_checkpoint(run / "checkpoint")
        if learner is None:
            raise SystemExit(f"no checkpoint in {run / 'checkpoint'}")
        task = json.loads((run / "metrics.json").read_text())["settings"]["task"]
        sampler = FixedRatioSampler(open_metadata(None, data_dir), data_dir,
                                    sampler_config_for(RunSettings(task=task, ablation="task_only", seed=seed)))
        gaps = action_gaps(learner, [to_learner_batch(sampler.sample()) for _ in range(batches)], seed=seed)
        print(json.dumps({"run": str(run), **{k: round(v, 4) for k, v in gaps.items()}}))


# ---------------------------------------------------------------------------------------------
# command line


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m learner.experiments.d4pg", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train offline from a store, evaluate, write metrics.json and curve.png")
    t.add_argument("--data-dir", type=Path, required=True, help="the store (learner/experiments/build_store.sh)")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--eval-every", type=int, default=1000, help="updates between normal-set evaluations")
    t.add_argument("--eval-repeats", type=int, default=1,
                   help="seeds per condition in the final evaluation (a noise-free policy in the deterministic "
                        "cage repeats the same episode)")
    t.add_argument("--eval-conditions", type=int, default=10, choices=range(1, 11), metavar="1..10",
                   help="conditions per set (default all 10; fewer only for smoke runs)")
    defaults = RunSettings()
    for f in fields(RunSettings):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            t.add_argument(flag, action=argparse.BooleanOptionalAction, default=getattr(defaults, f.name))
        else:
            kind = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            t.add_argument(flag, type=kind, default=getattr(defaults, f.name),
                           choices=ABLATIONS if f.name == "ablation" else None)
    pl = sub.add_parser("plot", help="learning curves of several runs in one PNG (a legend names each run)")
    pl.add_argument("--out", type=Path, required=True)
    pl.add_argument("runs", nargs="+", type=Path, help="run directories (with metrics.json) or metrics JSON files")
    tb = sub.add_parser("table", help="a Markdown table like Table II from run directories")
    tb.add_argument("runs", nargs="+", type=Path)
    ro = sub.add_parser("rollout", help="print what a trained policy does on one evaluation condition")
    ro.add_argument("run", type=Path, help="a run directory (its checkpoint/)")
    ro.add_argument("--condition", default="normal", choices=EVAL_SETS, help="evaluation set (default normal)")
    add_deprecated_spelling(ro, "--set", "--condition", dest="condition", choices=EVAL_SETS)
    ro.add_argument("--index", type=int, default=0, help="condition 0..9")
    ro.add_argument("--every", type=int, default=10, help="print every N steps")
    ag = sub.add_parser("action-gap", help="how much each run's critic cares about the action, on its task's demonstrations")
    ag.add_argument("runs", nargs="+", type=Path)
    ag.add_argument("--data-dir", type=Path, required=True)
    ag.add_argument("--batches", type=int, default=10)
    ag.add_argument("--seed", type=int, default=7)
    return p.parse_args(argv)


def _load_runs(paths: Sequence[Path]) -> list[dict]:
    """metrics.json of each run directory, or the file itself (a copy such as docs/results/d4pg_*/<run>.json)."""
    return [json.loads((p if p.is_file() else p / "metrics.json").read_text()) for p in paths]


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = parse_args(argv)
    if args.command == "train":
        settings = RunSettings(**{f.name: getattr(args, f.name) for f in fields(RunSettings)})
        summary = train(settings, args.data_dir, args.out, args.eval_every, args.eval_repeats, args.eval_conditions)
        print(json.dumps({"final": {k: v["success"] for k, v in summary["final"].items()},
                          "timings_s": summary["timings_s"]}))
    elif args.command == "plot":
        runs = _load_runs(args.runs)
        names = [p.stem if p.is_file() else p.name for p in args.runs]
        plot_runs(args.out, runs, [f"{run_label(r)} ({name})" for name, r in zip(names, runs)])
        print(args.out)
    elif args.command == "table":
        print(table_markdown(summarise_runs(_load_runs(args.runs))))
    elif args.command == "action-gap":
        print_action_gaps(args.runs, args.data_dir, args.batches, args.seed)
    else:
        print_rollout(args.run, args.condition, args.index, args.every)
    return 0


if __name__ == "__main__":
    sys.exit(main())
