"""Figures of the reward model's results, drawn with matplotlib's Agg canvas (no display needed).

    python -m reward_service.plots margins docs/results/reward_margins_counterfactual_store.json \
        --train-steps 4000 --out docs/images/reward_margins_counterfactual_store.png

Each function takes numbers, not models or episodes, and returns a `matplotlib.figure.Figure`, so a
test can read its axes, lines and legend before `save_png` writes it. `save_png` is also what the
learner's experiment figures (`learner.experiments.plots`) are saved with.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

DPI = 120
"""Pixels per inch of the saved PNGs: a 10 x 3.2 inch figure is 1200 x 384 pixels."""

TAU_S, TAU_R1 = 0.85, 0.9  # the sketch's success level and the reward model's success threshold


def new_figure(width_in: float, height_in: float, panels: int = 1) -> tuple[Figure, list]:
    """A figure on the Agg canvas with `panels` axes side by side (sizes in inches)."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, panels, squeeze=False)[0]
    return fig, list(axes)


def save_png(fig: Figure, path: str | os.PathLike, dpi: int = DPI) -> None:
    fig.savefig(path, format="png", dpi=dpi)


# --- test episodes of a reward model -----------------------------------------------------------


@dataclass(frozen=True)
class EpisodeCurves:
    """One episode's per-step values, each (T,): true progress, an oracle sketch and the predicted reward
    in [0, 1], and the env's success flag (0 or 1)."""

    title: str
    progress: np.ndarray
    sketch: np.ndarray
    predicted: np.ndarray
    env_success: np.ndarray


def episodes_figure(episodes: Sequence[EpisodeCurves], suptitle: str = "") -> Figure:
    """One panel per episode: progress (grey), sketch (blue), predicted reward (red) against the step,
    the steps the env counts as successful shaded green, tau_s and tau_r1 dashed."""
    fig, axes = new_figure(3.2 * max(1, len(episodes)), 3.0, max(1, len(episodes)))
    for ax, ep in zip(axes, episodes):
        steps = np.arange(len(ep.progress))
        ax.plot(steps, ep.progress, color="0.55", label="true progress")
        ax.plot(steps, ep.sketch, color="tab:blue", label="oracle sketch")
        ax.plot(steps, ep.predicted, color="tab:red", label="predicted reward")
        ax.fill_between(steps, 0, 1, where=np.asarray(ep.env_success) > 0, color="tab:green", alpha=0.15,
                        step="mid", label="env success")
        ax.axhline(TAU_S, color="tab:green", ls="--", lw=0.8, label=f"tau_s {TAU_S}")
        ax.axhline(TAU_R1, color="tab:red", ls="--", lw=0.8, label=f"tau_r1 {TAU_R1}")
        ax.set(xlim=(0, max(1, len(steps) - 1)), ylim=(-0.02, 1.02), xlabel="env step (0.1 s each)",
               ylabel="reward / progress (0-1)", title=ep.title)
        ax.grid(alpha=0.3)
    if episodes:
        axes[-1].legend(loc="center right", fontsize="small")
    if suptitle:
        fig.suptitle(suptitle)
    return fig


# --- the margins study ---------------------------------------------------------------------------


MARGIN_METRICS = (("pair_accuracy", "pair accuracy (progress gap > 0.1)"),
                  ("spearman_before_success", "Spearman before success"))
EPISODE_GROUPS = (("scripted", "tab:blue"), ("random_watcher", "tab:orange"))


def margins_table(runs: Sequence[Mapping]) -> dict[str, dict[str, dict[str, dict[str, list[float]]]]]:
    """task -> "mu_s:mu_r" (in the runs' order) -> episode group -> metric -> each seed's value."""
    out: dict = {}
    for run in runs:
        pair = f"{run['mu_s']:g}:{run['mu_r']:g}"
        groups = out.setdefault(run["task"], {}).setdefault(pair, {})
        for group, _ in EPISODE_GROUPS:
            for metric, _ in MARGIN_METRICS:
                value = run[group][metric]
                if value is not None:
                    groups.setdefault(group, {}).setdefault(metric, []).append(float(value))
    return out


def margins_figure(runs: Sequence[Mapping], train_steps: int) -> Figure:
    """A row of panels per task, one per metric: each mu_s:mu_r pair's mean over seeds (bars) per
    episode group, each seed a dot; only the runs of `train_steps` training steps."""
    runs = sorted((r for r in runs if r["train_steps"] == train_steps), key=lambda r: -r["mu_s"])
    table = margins_table(runs)
    tasks = sorted(table)
    fig = Figure(figsize=(10, 3.2 * len(tasks)), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(len(tasks), len(MARGIN_METRICS), squeeze=False)
    width = 0.38
    for row, task in zip(grid, tasks):
        pairs = list(table[task])
        x = np.arange(len(pairs))
        for ax, (metric, label) in zip(row, MARGIN_METRICS):
            for k, (group, colour) in enumerate(EPISODE_GROUPS):
                offset = (k - 0.5) * width
                values = [table[task][p].get(group, {}).get(metric, []) for p in pairs]
                means = [float(np.mean(v)) if v else np.nan for v in values]
                ax.bar(x + offset, means, width, color=colour, alpha=0.6, label=f"{group} episodes (mean)")
                for xi, v in zip(x, values):
                    ax.plot(np.full(len(v), xi + offset), v, "o", color=colour, ms=3)
            ax.axhline(0, color="black", lw=0.6)
            ax.set_xticks(x, pairs)
            ax.set(xlabel="margins mu_s:mu_r", ylabel=label, ylim=(-0.2, 1.05), title=f"{task}: {label}")
            ax.grid(axis="y", alpha=0.3)
    fig.legend(*grid[0][0].get_legend_handles_labels(), loc="outside lower center", ncols=len(EPISODE_GROUPS))
    seeds = sorted({len(v) for t in table.values() for g in t.values() for m in g.values() for v in m.values()})
    fig.suptitle(f"Reward model margins, held-out episodes ({train_steps} training steps, "
                 f"{'/'.join(map(str, seeds))} seeds per pair)")
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="reward result figures from their stored JSON")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("margins", help="the margins study (reward_margins_*.json's runs) as a PNG")
    m.add_argument("study", type=Path)
    m.add_argument("--train-steps", type=int, default=4000, help="plot the runs of this many training steps")
    m.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    study = json.loads(args.study.read_text())
    save_png(margins_figure(study["runs"], args.train_steps), args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
