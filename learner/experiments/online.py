"""Experiment: online learning from demonstrations in the cage (thesis Table 5.1), in one process.

    python -m learner.experiments.online run --task reach --method sac-stir2 --seed 0 --updates 20000 --out runs/online
    python -m learner.experiments.online report --out runs/online        # results.json, curves_<task>.png, table
    python -m learner.experiments.online report --out runs/online --include docs/online_results.json  # + earlier seeds

`run` writes `<out>/<task>__<method>__s<seed>.json`: the config, every agent episode (updates,
env steps, success, rolling success rate, R2 bonus, wall time), and the compute used. `report`
reads every run in `<out>` (and, with `--include`, the seeds of earlier `results.json` files) and
writes `results.json` (per task and method: final training success over the last 100 episodes,
updates and env steps to reach 90%, wall time, seeds, each seed's curve) and one learning curve PNG
per task (rolling success rate against updates, the mean over seeds, one colour per method, a legend),
and prints the table in the layout of the thesis's Table 5.1.

This is a script, not library code: it imports actors/ to run the cage; its figures come from
learner.experiments.plots.
State features: the robot's pose, velocities and gripper (18 of proprio's 24) and the task's target
position (3), as the thesis's 19 + x (slide: the block's position too, 24; lift_green: the green object's
position, orientation and velocity instead of a target, 28); with `--encoder` (SAC-PVE) a frozen encoder's features of its
cameras and the same 18 robot values, and the run's JSON records the encoder (path, sha256, cameras,
width) and the replay's measured bytes per transition against frames; with `--pixels` (the end-to-end
baseline) the same 18 robot values and the cameras' frames, the run's JSON recording the cameras, image size,
encoder size and the replay's measured bytes per transition.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from learner.online.audit import check_horizon, value_audit
from learner.online.cage import cage_encoder, cage_pixels, cage_task
from learner.online.loop import OnlineLoop
from learner.online.main import add_run_parsers, method_config_from_args
from learner.online.pixels import pixel_replay_memory
from learner.online.vision import replay_memory
from learner.experiments.plots import online_curves_figure
from reward_service.plots import save_png
from wire.progress import progress_bar, say

log = logging.getLogger(__name__)

THRESHOLD = 0.9
THESIS_TABLE = {  # Table 5.1 (RLBench), final training success / iterations to converge
    "reach": {"demo": "1.0 / 95k", "bc": "1.0 / 95k", "sail": "1.0 / 90k", "fd": "1.0 / 70k", "r2": "1.0 / 70k",
              "stir2": "1.0 / 50k"},
    "push_button": {"demo": ".60 / 170k", "bc": ".70 / 170k", "sail": ".95 / 140k", "fd": ".95 / 140k",
                    "r2": ".95 / 140k", "stir2": ".95 / 110k"},
    "slide": {"demo": ".78 / 300k", "bc": ".78 / 300k", "sail": ".80 / 300k", "fd": ".80 / 300k", "r2": ".78 / 300k",
              "stir2": ".82 / 300k"},
}


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def compute_info() -> dict:
    """The machine a run ran on: torch's CPU kernels round differently on different CPUs, and one rounding apart
    a seed's run takes another course (docs/ONLINE.md, "Reproducibility")."""
    return {"machine": platform.machine(), "cpu": _cpu_model(), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__,
            "load_average": list(os.getloadavg())}


def run_one(args: argparse.Namespace) -> Path:
    torch.set_num_threads(1)
    config = method_config_from_args(args, **({"num_initial_demos": 0} if args.no_demos else {}))
    encoder = cage_encoder(config)  # EncoderRefused before anything runs
    if args.audit_episodes > 0:
        try:
            check_horizon(args.audit_horizon, config.discount)
        except ValueError as e:
            raise SystemExit(f"online run: {e}") from None
    name = (args.method + ("-nodemo" if args.no_demos else "") + ("-pve" if encoder is not None else "")
            + ("-pixels" if config.pixels else ""))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{args.task}__{name}__s{args.seed}.json"
    loop = OnlineLoop(config, cage_task(args.task, encoder, cage_pixels(config)))
    frozen = None if encoder is None else {
        "path": config.encoder, "sha256": encoder.spec.encoder_sha256, "cameras": list(encoder.cameras),
        "features": encoder.dim, "replay_memory": replay_memory(loop.agent_buffer, loop.env.reset(seed=config.seed)[0], encoder)}
    end_to_end = None if not config.pixels else {
        "cameras": list(config.pixel_camera_names), "image_size": config.pixel_image_size,
        "encoder_parameters": sum(p.numel() for p in loop.learner.encoder.parameters()),
        "features": loop.learner.encoder.dim + loop.obs_dim, "replay_memory": pixel_replay_memory(loop.agent_buffer)}
    started = time.time()
    cpu0 = time.process_time()
    audit: dict | None = None

    bar = progress_bar(args.updates, f"online run {args.task} {name}", "update")

    def checkpoint(record) -> None:  # partial results survive an interrupted run
        bar.update(record.updates - bar.n)
        if record.episode % args.log_every == 0:
            say(f"online run: episode {record.episode} updates {record.updates}/{args.updates} env_steps "
                f"{record.env_steps} success_rate {record.success_rate:.2f}")
        if record.episode % 50 == 0:
            write(partial=True)

    def write(partial: bool) -> None:
        doc = {"task": args.task, "method": name, "seed": args.seed, "partial": partial,
               "config": config.to_json_dict(), **({"encoder": frozen} if frozen else {}),
               **({"pixels": end_to_end} if end_to_end else {}), "summary": loop.summary.to_json_dict(),
               "cpu_s": time.process_time() - cpu0, "wall_s": time.time() - started, "compute": compute_info(),
               **({"value_audit": audit} if audit else {})}
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc))
        tmp.replace(path)

    try:
        summary = loop.run(args.updates, log_every_episodes=args.log_every, on_episode=checkpoint)
    finally:
        bar.update(loop.summary.updates - bar.n)  # the updates after the last episode
        bar.close()
    if args.audit_episodes > 0 and not config.pixels:
        write(partial=True)  # the run itself is kept while the audit rolls out
        say(f"online run: value audit, {args.audit_episodes} episodes up to {args.audit_horizon} steps")
        audit = value_audit(loop, args.audit_episodes, args.audit_horizon)
    write(partial=False)
    last = summary.history[-1] if summary.history else None
    print(json.dumps({"file": str(path), "updates": summary.updates, "env_steps": summary.env_steps,
                      "episodes": len(summary.history), "final_success_rate": last.success_rate if last else None,
                      "wall_s": round(summary.wall_s, 1), "updates_per_s": round(summary.updates_per_s, 1),
                      **({"encoder": frozen} if frozen else {}), **({"pixels": end_to_end} if end_to_end else {})}))
    return path


# --- report ------------------------------------------------------------------------------------


def first_reaching(history: list[dict], threshold: float, min_episodes: int) -> dict | None:
    """The first episode at which the rolling success rate reached `threshold` (after `min_episodes`)."""
    for h in history:
        if h["episode"] + 1 >= min_episodes and h["success_rate"] >= threshold:
            return h
    return None


def curve_on_grid(history: list[dict], grid: np.ndarray) -> np.ndarray:
    """Rolling success rate as a step function of updates, sampled on `grid` (NaN before the first episode)."""
    updates = np.array([h["updates"] for h in history], np.float64)
    rates = np.array([h["success_rate"] for h in history], np.float64)
    idx = np.searchsorted(updates, grid, side="right") - 1
    return np.where(idx >= 0, rates[np.clip(idx, 0, None)], np.nan)


def seed_entry(run: dict, min_episodes: int) -> dict:
    """One run's row of results.json; `curve` is its learning curve, [updates, rolling success] per episode."""
    hist = run["summary"]["history"]
    hit = first_reaching(hist, THRESHOLD, min_episodes)
    return {
        "seed": run["seed"], "partial": run.get("partial", False), "updates": run["summary"]["updates"],
        "env_steps": run["summary"]["env_steps"], "episodes": len(hist),
        "final_success_rate": hist[-1]["success_rate"],
        "best_success_rate": max(h["success_rate"] for h in hist if h["episode"] + 1 >= min(min_episodes, len(hist))),
        "successes": int(sum(h["success"] for h in hist)),
        "updates_to_90": hit["updates"] if hit else None, "env_steps_to_90": hit["env_steps"] if hit else None,
        "wall_s": run["summary"]["wall_s"], "cpu_s": run.get("cpu_s"), "cpu": run.get("compute", {}).get("cpu"),
        "demo_episodes": run["summary"]["demo_episodes"], "updates_per_s": run["summary"]["updates_per_s"],
        "curve": [[h["updates"], h["success_rate"]] for h in hist],
    }


def aggregate(results: dict) -> dict:
    """(Re)compute each method's means over its `seeds`, in place."""
    for methods in results.values():
        for entry in methods.values():
            seeds = entry["seeds"]
            entry["final_success_rate_mean"] = float(np.mean([s["final_success_rate"] for s in seeds]))
            entry["best_success_rate_mean"] = float(np.mean([s["best_success_rate"] for s in seeds]))
            reached = [s["updates_to_90"] for s in seeds if s["updates_to_90"] is not None]
            entry["seeds_reaching_90"] = len(reached)
            entry["updates_to_90_mean"] = float(np.mean(reached)) if reached else None
    return results


def summarise(runs: list[dict], min_episodes: int) -> dict:
    out: dict = {}
    for run in runs:
        if run["summary"]["history"]:
            out.setdefault(run["task"], {}).setdefault(run["method"], {"seeds": []})["seeds"].append(
                seed_entry(run, min_episodes))
    return aggregate(out)


def merge_results(results: dict, earlier: dict) -> list[tuple]:
    """Add the seeds of an earlier `results.json` (`earlier`) that `results` lacks, then re-aggregate.
    A (task, method, seed) already in `results` keeps its entry; returns the skipped earlier ones."""
    skipped = []
    for task, methods in earlier.items():
        for method, entry in methods.items():
            have = results.setdefault(task, {}).setdefault(method, {"seeds": []})["seeds"]
            for s in entry["seeds"]:
                if any(h["seed"] == s["seed"] for h in have):
                    skipped.append((task, method, s["seed"]))
                else:
                    have.append(dict(s))
    aggregate(results)
    return skipped


def results_json(results: dict) -> str:
    """results.json text, indented, with each curve on one line."""
    curves: dict[str, str] = {}
    doc = json.loads(json.dumps(results))
    for methods in doc.values():
        for entry in methods.values():
            for s in entry["seeds"]:
                if "curve" in s:
                    token = f"@curve{len(curves)}@"
                    curves[token] = json.dumps(s["curve"], separators=(",", ":"))
                    s["curve"] = token
    text = json.dumps(doc, indent=1)
    for token, curve in curves.items():
        text = text.replace(f'"{token}"', curve)
    return text


def plot_task(path: Path, task: str, methods: dict) -> list[tuple]:
    """Rolling success (0-1) against updates (0 to the longest run), the mean over seeds per method
    (`learner.experiments.plots.online_curves_figure`); dashed: 90%. `methods`: one task's results
    (method -> entry); seeds without a `curve` (earlier results.json files that did not store one) are
    left out and returned as (method, seed). Nothing is written if no seed has a curve."""
    missing = [(m, s["seed"]) for m, e in sorted(methods.items()) for s in e["seeds"] if not s.get("curve")]
    with_curve = {m: [s for s in e["seeds"] if s.get("curve")] for m, e in methods.items()}
    with_curve = {m: seeds for m, seeds in with_curve.items() if seeds}
    if not with_curve:
        return missing
    max_updates = max(s["updates"] for seeds in with_curve.values() for s in seeds)
    grid = np.linspace(0, max_updates, 300)
    means = {}
    for method, seeds in sorted(with_curve.items()):
        curves = [curve_on_grid([{"updates": u, "success_rate": r} for u, r in s["curve"]], grid) for s in seeds]
        # before a run's first episode (pre-training) it has had no success: 0
        means[method] = (np.nan_to_num(np.vstack(curves), nan=0.0).mean(axis=0), len(seeds))
    save_png(online_curves_figure(task, grid, means, THRESHOLD), path)
    return missing


def _cell(entry: dict | None) -> str:
    if entry is None:
        return "-"
    to90 = f"{entry['updates_to_90_mean'] / 1000:.1f}k" if entry["updates_to_90_mean"] is not None else "not reached"
    n, hit = len(entry["seeds"]), entry["seeds_reaching_90"]
    partial = sum(s["partial"] for s in entry["seeds"])
    budget = max(s["updates"] for s in entry["seeds"]) / 1000
    note = f", {partial} still running" if partial else ""
    return f"{entry['final_success_rate_mean']:.2f} / {to90} ({hit}/{n} seeds, {budget:.0f}k budget{note})"


def markdown_table(results: dict) -> str:
    """Table 5.1's layout: rows tasks (ours, then the thesis's), columns methods; cells final training
    success rate / updates to 90% (ours: the mean over the seeds that reached it)."""
    components = [c for c in ("demo", "bc", "sail", "fd", "r2", "stir2")
                  if any(f"sac-{c}" in methods for methods in results.values())]
    names = {"demo": "SAC-Demo", "bc": "SAC-BC", "sail": "SAC-SAIL", "fd": "SAC-fD", "r2": "SAC-R2", "stir2": "SAC-STIR2"}
    lines = ["| task | " + " | ".join(names[c] for c in components) + " |",
             "|---|" + "---|" * len(components)]
    for task, methods in sorted(results.items()):
        lines.append(f"| {task} (ours) | " + " | ".join(_cell(methods.get(f"sac-{c}")) for c in components) + " |")
        lines.append(f"| {task} (thesis, RLBench) | " + " | ".join(THESIS_TABLE.get(task, {}).get(c, "-") for c in components) + " |")
    return "\n".join(lines)


def per_run_table(results: dict) -> str:
    """One row per run: final and best rolling success, successes, env steps, wall and CPU time."""
    lines = ["| task | method | seed | updates | final | best | successful episodes | env steps | demos | wall s | CPU s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for task, methods in sorted(results.items()):
        for method, entry in sorted(methods.items()):
            for s in sorted(entry["seeds"], key=lambda s: s["seed"]):
                lines.append(f"| {task} | {method} | {s['seed']} | {s['updates']} | {s['final_success_rate']:.2f} | "
                             f"{s['best_success_rate']:.2f} | {s['successes']} / {s['episodes']} | {s['env_steps']} | "
                             f"{s['demo_episodes']} | {s['wall_s']:.0f} | {s['cpu_s'] or 0:.0f} |")
    return "\n".join(lines)


RECORD_KEYS = {  # a record's key: its seed entry's key (seed_entry)
    "seed": "seed", "updates": "updates", "env_steps": "env_steps", "final": "final_success_rate",
    "best": "best_success_rate", "updates_to_90": "updates_to_90", "env_steps_to_90": "env_steps_to_90",
    "episodes": "episodes", "successes": "successes", "demo_episodes": "demo_episodes", "wall_s": "wall_s",
    "cpu_s": "cpu_s", "updates_per_s": "updates_per_s", "partial": "partial", "cpu": "cpu", "curve": "curve"}


def table_records(results: dict) -> list[dict]:
    """results.json flattened to one record per run: {task, method, seed, updates, env_steps, final, best,
    updates_to_90, ...} (RECORD_KEYS), in task, method, seed order: what docs/results/table_5_1.json holds."""
    return [{"task": task, "method": method, **{k: s.get(v) for k, v in RECORD_KEYS.items()}}
            for task, methods in sorted(results.items()) for method, entry in sorted(methods.items())
            for s in sorted(entry["seeds"], key=lambda s: s["seed"])]


def results_from_records(records: list[dict]) -> dict:
    """The inverse of `table_records`, aggregated: the tables are made from the records alone."""
    results: dict = {}
    for r in records:
        results.setdefault(r["task"], {}).setdefault(r["method"], {"seeds": []})["seeds"].append(
            {v: r.get(k) for k, v in RECORD_KEYS.items()})
    return aggregate(results)


def records_json(records: list[dict]) -> str:
    """The records, one per line-group, each curve on one line."""
    return "[\n" + ",\n".join(json.dumps(r, separators=(", ", ": ")) for r in records) + "\n]\n"


def generated_tables(records: list[dict]) -> str:
    """Table 5.1's layout and the per-run table, made from the records alone (`flywheel online table`)."""
    results = results_from_records(records)
    return markdown_table(results) + "\n\n" + per_run_table(results) + "\n"


def table(args: argparse.Namespace) -> int:
    print(generated_tables(json.loads(Path(args.records).read_text())), end="")
    return 0


def report(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    paths = [p for d in (out, *(Path(d) for d in getattr(args, "runs_from", None) or ())) for p in sorted(d.glob("*__*__s*.json"))]
    runs = [json.loads(p.read_text()) for p in paths]
    results = summarise(runs, args.min_episodes)
    for earlier in getattr(args, "include", None) or ():  # earlier results.json files: their seeds join the table
        for task, method, seed in merge_results(results, json.loads(Path(earlier).read_text())):
            print(f"{earlier}: {task} {method} seed {seed} is also in {out}, kept the run in {out}", file=sys.stderr)
    for task, methods in sorted(results.items()):
        missing = plot_task(out / f"curves_{task}.png", task, methods)
        if missing:
            print(f"curves_{task}.png: no stored curve for " + ", ".join(f"{m} s{s}" for m, s in missing)
                  + " (left out)", file=sys.stderr)
    (out / "results.json").write_text(results_json(results))
    if getattr(args, "records", None):
        Path(args.records).write_text(records_json(table_records(results)))
    print(markdown_table(results))
    print()
    print(per_run_table(results))
    for task, methods in sorted(results.items()):
        print(f"\n{task}: final training success (last 100 episodes) / updates to 90%  [thesis Table 5.1]")
        for method, e in sorted(methods.items()):
            component = method.split("-", 1)[1].replace("-nodemo", "")
            to90 = f"{e['updates_to_90_mean'] / 1000:.1f}k" if e["updates_to_90_mean"] is not None else "not reached"
            thesis = THESIS_TABLE.get(task, {}).get(component, "-") if "nodemo" not in method else "-"
            print(f"  {method:22s} {e['final_success_rate_mean']:.2f} / {to90:12s} seeds {len(e['seeds'])} "
                  f"(reached 90%: {e['seeds_reaching_90']})  thesis {thesis}")
    return results


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_run_parsers(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", force=True)
    args = parse_args(argv)
    return args.func(args) or 0


if __name__ == "__main__":
    sys.exit(main())
