"""Experiment: oracle-sketched cage episodes -> reward model -> metrics on held-out episodes.

    python -m reward_service.experiment --task lift_green --episodes 300 --variant state --out runs/rw

Generates `--episodes` training episodes in the cage (a mix of the task's scripted expert and
random_watcher; state only for the state variant, with cameras for the pixel variant), sketches each
with oracle annotators, trains a reward model (90/10 split by episode inside), evaluates on
`--test-episodes` further episodes from disjoint seeds, and writes to `--out`:
  metrics.json   figures, settings and timings
  plot.png       4 test episodes against the env step: oracle sketch (blue), predicted reward (red), true
                 progress (grey), env success (green shading), tau_s 0.85 (green dashes) and tau_r1 0.9
                 (red dashes), with a legend (matplotlib, reward_service.plots)
  model/         weights.safetensors + config.json

With `--variant pixel --encoder DIR` the model reads a pre-trained vision encoder's frozen features of the
cameras (`reward_service.vision`), trained with the pixel variant's settings; metrics.json then has the
encoder's sha256 and the seconds spent encoding the frames once (`training.encode_s`).

This is a script, not library code: it imports actors/ to run the cage.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from reward_service.losses import SketchLossConstants
from reward_service.metrics import evaluate, metrics_from_predictions
from reward_service.networks import RewardModelConfig, predict_rewards
from reward_service.oracle import oracle_sketch
from reward_service.plots import EpisodeCurves, episodes_figure, save_png
from reward_service.training import RewardExample, TrainConfig, save_reward_model, train_reward_model
from reward_service.vision import with_pretrained_encoder
from wire.episode_file import EpisodeData, concat_batches
from wire.messages import EpisodeEnd, EpisodeStart, StepBatch

log = logging.getLogger("reward_service.experiment")

PIXEL_CAMERAS = ("front_left", "wrist")
TEST_SEED_OFFSET = 1_000_000  # test episodes' seeds never meet the training episodes'


# ---------------------------------------------------------------------------------------------
# data


def policy_plan(episodes: int, expert_fraction: float, seed: int) -> list[str]:
    """Which policy runs each episode: round(expert_fraction * n) experts, the rest random_watcher, shuffled."""
    n_expert = int(round(expert_fraction * episodes))
    plan = ["expert"] * n_expert + ["random_watcher"] * (episodes - n_expert)
    return [plan[i] for i in np.random.default_rng(seed).permutation(episodes)]


def generate_episodes(task: str, policies: Sequence[str], first_seed: int, cameras: tuple[str, ...]) -> list[EpisodeData]:
    """Run one episode per entry of `policies` (seeds first_seed, first_seed + 1, ...) in the cage."""
    from actors.cage import CageEnv
    from actors.policies import make_policy
    from actors.runner import run_episode

    env = CageEnv(task=task, cameras=cameras, condition="train")
    made = {name: make_policy(name, task, first_seed) for name in set(policies)}
    episodes = []
    try:
        for i, name in enumerate(policies):
            start, end, batches = None, None, []
            for msg in run_episode(env, made[name], actor_id="reward-experiment", seed=first_seed + i):
                if isinstance(msg, EpisodeStart):
                    start = msg
                elif isinstance(msg, StepBatch):
                    batches.append(msg)
                elif isinstance(msg, EpisodeEnd):
                    end = msg
            episodes.append(EpisodeData(start, end, concat_batches(batches)))
    finally:
        env.close()
    return episodes


def sketch_episodes(episodes: Sequence[EpisodeData], annotators: int, per_episode: int, seed: int) -> list[RewardExample]:
    """`per_episode` distinct oracle annotators (of `annotators`) sketch every episode."""
    rng = np.random.default_rng(seed)
    examples = []
    for ep in episodes:
        for a in rng.choice(annotators, size=min(per_episode, annotators), replace=False):
            steps = ep.steps
            sketch = oracle_sketch(steps.progress, ep.start.episode_id, f"oracle-{a}", steps.env_success)
            examples.append(RewardExample(ep.start.episode_id, steps.observations, sketch, f"oracle-{a}"))
    return examples


# ---------------------------------------------------------------------------------------------
# the plot


def plot_episodes(path: Path, model, episodes: Sequence[EpisodeData], title: str = "") -> None:
    """One panel per episode, side by side (`reward_service.plots.episodes_figure`)."""
    curves = []
    for ep in episodes:
        steps = ep.steps
        outcome = "success" if ep.end.env_success else "failure"
        curves.append(EpisodeCurves(
            title=f"{ep.start.policy_name}, {outcome}", progress=steps.progress,
            sketch=oracle_sketch(steps.progress, ep.start.episode_id, "oracle-0", steps.env_success),
            predicted=predict_rewards(model, steps.observations), env_success=steps.env_success))
    save_png(episodes_figure(curves, title), path)


def pick_plot_episodes(episodes: Sequence[EpisodeData]) -> list[EpisodeData]:
    """Up to 4: two successful experts, a failed expert, a random_watcher (whatever exists)."""
    expert_ok = [e for e in episodes if e.start.policy_name == "expert" and e.end.env_success]
    expert_fail = [e for e in episodes if e.start.policy_name == "expert" and not e.end.env_success]
    watcher = [e for e in episodes if e.start.policy_name == "random_watcher"]
    chosen = expert_ok[:2] + expert_fail[:1] + watcher[:1]
    rest = [e for e in episodes if all(e is not c for c in chosen)]
    return (chosen + rest)[:4]


# ---------------------------------------------------------------------------------------------
# the experiment


def metrics_by_policy(model, episodes: Sequence[EpisodeData]) -> dict[str, dict]:
    out = {"all": evaluate(model, episodes).to_json_dict()}
    for name in ("expert", "random_watcher"):
        subset = [e for e in episodes if e.start.policy_name == name]
        if subset:
            out[name] = evaluate(model, subset).to_json_dict()
    return out


def oracle_ceiling(episodes: Sequence[EpisodeData], annotators: int) -> dict[str, dict]:
    """The metrics of the oracle's own sketches taken as rewards: what the labels themselves achieve."""
    out = {}
    for name in ("all", "expert", "random_watcher"):
        subset = [e for e in episodes if name == "all" or e.start.policy_name == name]
        if not subset:
            continue
        rows = [(oracle_sketch(e.steps.progress, e.start.episode_id, f"oracle-{a}", e.steps.env_success),
                 e.steps.progress, e.steps.env_success) for e in subset for a in range(annotators)]
        out[name] = metrics_from_predictions(*zip(*rows)).to_json_dict()
    return out


def configs_for(args: argparse.Namespace) -> tuple[RewardModelConfig, TrainConfig, int]:
    """(model config, training config, training steps) of a run."""
    constants = SketchLossConstants(mu_s=args.mu_s, mu_r=args.mu_r)
    config = RewardModelConfig(variant=args.variant, cameras=PIXEL_CAMERAS)
    if args.variant == "state":
        return config, TrainConfig(eval_every=args.eval_every, constants=constants), args.steps or 4000
    # pixel: fewer frames per batch (every frame costs two ResNet passes on the CPU), a gentler step
    train_config = TrainConfig(episodes_per_batch=8, frames_per_episode=8, learning_rate=3e-4,
                               eval_every=args.eval_every, constants=constants)
    return config, train_config, args.steps or 1500


def run_experiment(args: argparse.Namespace) -> dict:
    """Generate, sketch, train, evaluate, plot; writes metrics.json, plot.png and model/ under args.out."""
    # one thread for the small MLP: under contention two OpenMP threads made its steps ~40x slower
    torch.set_num_threads(args.threads or (1 if args.variant == "state" else os.cpu_count() or 1))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cameras = PIXEL_CAMERAS if args.variant == "pixel" else ()
    config, train_config, steps = configs_for(args)
    weights = None
    if args.encoder:
        config, weights = with_pretrained_encoder(config, args.encoder)  # EncoderRefused, one line
    timings = {}

    began = time.perf_counter()
    train_episodes = generate_episodes(args.task, policy_plan(args.episodes, args.expert_fraction, args.seed), args.seed, cameras)
    test_plan = policy_plan(args.test_episodes, args.expert_fraction, args.seed + 1)
    test_episodes = generate_episodes(args.task, test_plan, args.seed + TEST_SEED_OFFSET, cameras)
    timings["generate_s"] = time.perf_counter() - began
    log.info("generated %d + %d episodes in %.1f s", len(train_episodes), len(test_episodes), timings["generate_s"])

    examples = sketch_episodes(train_episodes, args.annotators, args.sketches_per_episode, args.seed)
    model, report = train_reward_model(examples, config, steps, args.seed, train_config, image_encoder=weights)
    timings["train_s"] = report.wall_time_s
    log.info("trained %d steps in %.1f s; best val loss %.4f at %d", steps, report.wall_time_s, report.best_val_loss, report.best_step)

    began = time.perf_counter()
    by_id = {e.start.episode_id: e for e in train_episodes}
    val_episodes = [by_id[i] for i in report.val_episode_ids]
    results = {
        "test": metrics_by_policy(model, test_episodes),
        "validation_split": metrics_by_policy(model, val_episodes),
        "oracle_sketches_as_rewards_test": oracle_ceiling(test_episodes, args.annotators),
    }
    timings["evaluate_s"] = time.perf_counter() - began
    save_reward_model(model, out / "model")
    plot_episodes(out / "plot.png", model, pick_plot_episodes(test_episodes),
                  f"{args.task}, {args.variant} reward model (mu_s {args.mu_s:g}, mu_r {args.mu_r:g}): test episodes")

    summary = {
        "command": " ".join(["python -m reward_service.experiment", *sys.argv[1:]]),
        "task": args.task,
        "variant": args.variant,
        "encoder": {"path": args.encoder, "sha256": config.image_encoder_sha256} if args.encoder else None,
        "episodes": {"train": len(train_episodes), "test": len(test_episodes),
                     "train_expert": sum(e.start.policy_name == "expert" for e in train_episodes),
                     "train_successes": sum(bool(e.end.env_success) for e in train_episodes),
                     "test_successes": sum(bool(e.end.env_success) for e in test_episodes)},
        "sketches": len(examples),
        "annotators": args.annotators,
        "metrics": results,
        "training": report.to_json_dict(),
        "model_config": config.to_json_dict(),
        "train_config": {**{k: v for k, v in vars(train_config).items() if k != "constants"},
                         "constants": vars(train_config.constants)},
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "python": platform.python_version()},
    }
    (out / "metrics.json").write_text(json.dumps(_json_safe(summary), indent=2) + "\n")
    return summary


def _json_safe(x):
    if isinstance(x, float):
        return None if not math.isfinite(x) else round(x, 5)
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m reward_service.experiment", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="lift_green", choices=("lift_green", "stack_green_on_red", "lift_cloth"))
    p.add_argument("--episodes", type=int, default=300, help="training episodes (sketched)")
    p.add_argument("--test-episodes", type=int, default=60, help="held-out episodes for the metrics")
    p.add_argument("--variant", default="state", choices=("state", "pixel"))
    p.add_argument("--encoder", default="", metavar="DIR_OR_FILE",
                   help="with --variant pixel: a pre-trained vision encoder (flywheel encoder train's v<n>/) read frozen")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--steps", type=int, default=0, help="training steps (0: 4000 state, 1500 pixel)")
    p.add_argument("--eval-every", type=int, default=250, help="steps between validation losses")
    p.add_argument("--expert-fraction", type=float, default=0.6)
    p.add_argument("--annotators", type=int, default=3, help="size of the oracle annotator pool")
    p.add_argument("--sketches-per-episode", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mu-s", type=float, default=0.2, help="sketch margin of L_rank (paper: 0.2); for ablations")
    p.add_argument("--mu-r", type=float, default=0.1, help="reward margin of L_rank (paper: 0.1); for ablations")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (0: 1 for state, all cores for pixel; tiny MLPs run faster on one)")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    summary = run_experiment(parse_args(argv))
    print(json.dumps(_json_safe({"metrics": summary["metrics"]["test"], "timings_s": summary["timings_s"]}), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
