"""`flywheel reward-metrics`: how good a stored reward model is on the store's held-out episodes, by type.

Held out means not sketched for the task (the model never trained on them). Every complete stored
episode of the task that has a true progress measure is scored (scripted, random_watcher, agent,
intervention, teleoperation, evaluation alike), grouped by episode type, with `reward_service.metrics`:
pair accuracy at a true-progress gap above 0.1, Spearman over the steps before success, success
precision and recall of reward > tau_r1. The targets are those a model must meet before its rewards
are trusted by the learner; the report says which are met.

    flywheel reward-metrics --data-dir data --task lift_green              # the newest model
    flywheel reward-metrics --data-dir data --task lift_green --version 2 --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from storage_service.client import NesReader

if TYPE_CHECKING:
    from reward_service.metrics import RewardMetrics

TARGETS = {"pair_accuracy_mean": 0.95, "spearman_before_success_mean": 0.85, "success_precision": 0.95,
           "success_recall": 0.95}
"""What a reward model must reach on held-out episodes of every type (higher is better)."""

HELD_OUT_SQL = (  # the newest `limit` held-out episodes of each type: a loop's latest generation is never cut
    "SELECT episode_id, episode_type FROM (SELECT e.episode_id, e.episode_type, row_number() OVER "
    "(PARTITION BY e.episode_type ORDER BY e.start_time_ns DESC) AS newest FROM episodes e "
    "WHERE e.task = ? AND e.complete AND e.file_path <> '' "
    "AND NOT EXISTS (SELECT 1 FROM reward_sketches s WHERE s.episode_id = e.episode_id AND s.task = ?) {where}) "
    "AS held_out WHERE newest <= ? ORDER BY episode_type, episode_id")


def held_out_report(nes: NesReader, model_dir: Path, task: str, version: int | None = None, where: str = "",
                    limit: int = 1000) -> dict:
    """{"task", "version", "by_type": {type: metrics dict}, "all": metrics dict, "targets", "met"}."""
    from reward_service.metrics import metrics_from_predictions  # torch: only when a report runs, not for
    from reward_service.networks import predict_rewards           # every `flywheel` command's parser
    from reward_service.training import load_reward_model

    if version is None:
        rows = nes.query("SELECT max(version) FROM reward_models WHERE task = ?", [task]).rows
        version = rows[0][0] if rows and rows[0][0] is not None else None
        if version is None:
            raise LookupError(f"NES has no reward model for {task!r}")
    model = load_reward_model(model_dir / task / f"v{version}")
    sql = HELD_OUT_SQL.format(where=f"AND ({where})" if where else "")
    groups: dict[str, tuple[list, list, list]] = {}
    for stored in nes.episodes(sql, [task, task, limit]):
        steps = stored.data().steps
        if steps is None or not np.isfinite(steps.progress).all():
            continue  # no true progress to compare with
        rewards, progress, success = groups.setdefault(stored.row.episode_type, ([], [], []))
        rewards.append(predict_rewards(model, steps.observations))
        progress.append(np.asarray(steps.progress, np.float64))
        success.append(np.asarray(steps.env_success))
    if not groups:
        raise LookupError(f"no held-out {task} episodes with a progress measure in the store")
    by_type = {kind: metrics_from_predictions(*arrays) for kind, arrays in sorted(groups.items())}
    everything = metrics_from_predictions(*(sum((list(g[i]) for g in groups.values()), []) for i in range(3)))
    return {"task": task, "version": int(version), "targets": TARGETS,
            "by_type": {k: m.to_json_dict() for k, m in by_type.items()}, "all": everything.to_json_dict(),
            "met": {k: _met(m) for k, m in {**by_type, "all": everything}.items()}}


def _met(m: RewardMetrics) -> dict[str, bool | None]:
    """Each target: met, missed, or None where the type has nothing to measure it on (e.g. no successes)."""
    out = {}
    for name, target in TARGETS.items():
        value = getattr(m, name)
        out[name] = None if not math.isfinite(value) else bool(value >= target)
    return out


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("reward-metrics", help="a stored reward model's metrics on the held-out (unsketched) "
                                                     "episodes of the store, by episode type, against the targets")
    p.add_argument("--data-dir", default="data", help="the store (default ./data)")
    p.add_argument("--db", default=None, help="metadata URL (default: <data-dir>/nes.sqlite3)")
    p.add_argument("--model-dir", default=None, help="reward models (default <data-dir>/reward_models)")
    p.add_argument("--task", required=True)
    p.add_argument("--version", type=int, default=None, help="model version (default: the newest in NES)")
    p.add_argument("--where", default="", help="an extra SQL condition on episodes e, e.g. \"e.condition = 'train'\"")
    p.add_argument("--limit", type=int, default=1000, help="held-out episodes per type at most, the newest")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object as the last line")
    p.set_defaults(func=main)


def _cell(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def main(args: argparse.Namespace) -> int:
    data_dir = Path(args.data_dir)
    model_dir = Path(args.model_dir) if args.model_dir else data_dir / "reward_models"
    try:
        with NesReader(data_dir, args.db) as nes:
            report = held_out_report(nes, model_dir, args.task, args.version, args.where, args.limit)
    except (LookupError, OSError, ValueError) as e:
        print(f"flywheel reward-metrics: {e}", file=sys.stderr)
        return 2
    print(f"reward model {report['task']} v{report['version']} on held-out episodes (targets: "
          + ", ".join(f"{k} >= {v}" for k, v in TARGETS.items()) + ")")
    print(f"{'type':<16}{'episodes':>9}{'pair acc':>10}{'spearman<S':>12}{'precision':>11}{'recall':>8}  met")
    for kind, m in {**report["by_type"], "all": report["all"]}.items():
        met = report["met"][kind]
        print(f"{kind:<16}{m['episodes']:>9}{_cell(m['pair_accuracy_mean']):>10}"
              f"{_cell(m['spearman_before_success_mean']):>12}{_cell(m['success_precision']):>11}"
              f"{_cell(m['success_recall']):>8}  " + " ".join({True: "y", False: "n", None: "-"}[met[k]] for k in TARGETS))
    if args.json:
        print(json.dumps(report))
    return 0
