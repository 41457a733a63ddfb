"""Experiment: choose the sketch loss's margins (mu_s, mu_r) by the held-out metrics of a real store.

    python -m reward_service.experiment_margins --data-dir runs/cfstore --task lift_green \\
        --margins 0.2:0.1,0.1:0.05,0.05:0.02 --out runs/margins

For each `mu_s:mu_r` pair, trains a state reward model exactly as `flywheel reward` does (the store's
sketches of the task, the service's steps and seed), only the two margins changed, saves it under
`--out/<pair>/<task>/v1/`, and scores it with `flywheel reward-metrics`'s own code on the store's
held-out (unsketched) episodes by type. Prints one line per pair and, as the last line, one JSON object
with every report. The store is read, never written.

This is a script, not library code.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from reward_service.config import RewardServiceConfig
from reward_service.losses import PAPER_CONSTANTS
from reward_service.networks import RewardModelConfig
from reward_service.report import held_out_report
from reward_service.service import SKETCHES_SQL, values_from_blob
from reward_service.training import RewardExample, TrainConfig, save_reward_model, train_reward_model
from storage_service.client import NesReader

def sketched_examples(nes: NesReader, task: str, keys: tuple[str, ...]) -> list[RewardExample]:
    """The task's sketches as the reward service reads them (one example per sketch)."""
    rows = nes.query(SKETCHES_SQL, [task], max_rows=100_000).rows
    observations: dict[str, dict] = {}
    for stored in nes.episodes("SELECT DISTINCT s.episode_id FROM reward_sketches s WHERE s.task = ?", [task],
                               max_rows=100_000):
        steps = stored.data().steps
        observations[stored.row.episode_id] = {k: steps.observations[k] for k in keys}
    return [RewardExample(episode_id, observations[episode_id], values_from_blob(blob), annotator)
            for episode_id, annotator, blob in rows if episode_id in observations]


def parse_margins(text: str) -> list[tuple[float, float]]:
    pairs = []
    for item in text.split(","):
        mu_s, sep, mu_r = item.partition(":")
        if not sep:
            raise argparse.ArgumentTypeError(f"margins are mu_s:mu_r pairs, got {item!r}")
        pairs.append((float(mu_s), float(mu_r)))
    return pairs


def study(data_dir: Path, task: str, margins: Sequence[tuple[float, float]], out: Path, steps: int, seed: int) -> dict:
    config = RewardModelConfig(variant="state")
    reports = []
    with NesReader(data_dir) as nes:
        examples = sketched_examples(nes, task, config.input_keys)
        for mu_s, mu_r in margins:
            began = time.perf_counter()
            constants = replace(PAPER_CONSTANTS, mu_s=mu_s, mu_r=mu_r)
            model, train_report = train_reward_model(examples, config, steps, seed=seed,
                                                     train_config=TrainConfig(constants=constants))
            model_dir = out / f"mu_s{mu_s:g}-mu_r{mu_r:g}"
            save_reward_model(model, model_dir / task / "v1")
            report = held_out_report(nes, model_dir, task, version=1)
            report.update(mu_s=mu_s, mu_r=mu_r, train_steps=steps, seed=seed, sketches=len(examples),
                          best_val_loss=train_report.best_val_loss, wall_s=round(time.perf_counter() - began, 1))
            reports.append(report)
            cells = [f"{kind} {m['pair_accuracy_mean']:.3f}/{m['spearman_before_success_mean']:.3f}"
                     for kind, m in report["by_type"].items()]
            print(f"mu_s {mu_s:g} mu_r {mu_r:g}: pair accuracy / Spearman before success: {', '.join(cells)}; "
                  f"all: precision {report['all']['success_precision']}, recall {report['all']['success_recall']}",
                  flush=True)
    return {"task": task, "data_dir": str(data_dir), "reports": reports}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reward_service.experiment_margins", description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--margins", type=parse_margins, default=parse_margins("0.2:0.1,0.1:0.05,0.05:0.02"),
                   help="comma-separated mu_s:mu_r pairs (the paper's: 0.2:0.1)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=RewardServiceConfig.train_steps,
                   help="training steps (default: the reward service's, %(default)s)")
    p.add_argument("--seed", type=int, default=RewardServiceConfig.seed + 1, help="the service's seed for v1")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    result = study(args.data_dir, args.task, args.margins, args.out, args.steps, args.seed)
    print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
