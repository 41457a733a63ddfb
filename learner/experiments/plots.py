"""Figures of the learners' experiments (matplotlib, Agg canvas), saved with `reward_service.plots.save_png`.

`d4pg_curves_figure` draws what `python -m learner.experiments.d4pg plot` writes; `online_curves_figure`
what `flywheel online report` writes per task. Both take the numbers stored in the runs' JSON and
return a `Figure`, so a test can read its axes, lines and legend before it is saved.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MultipleLocator

from reward_service.plots import new_figure

SUCCESS_TARGET, SUCCESS_HALF = 0.8, 0.5  # the D4PG panels' reference lines


def d4pg_curves_figure(curves: Sequence[Sequence[Mapping[str, float]]], labels: Sequence[str], max_step: int,
                       v_max: float = 100.0, title: str = "") -> Figure:
    """Left: each run's success on the normal evaluation set against learner updates (colour i for
    run i, in order). Right: the critic's Q of the data's actions (solid) and of the policy's (dashed)
    in return units, 0 .. v_max. Dotted: success 0.8 and 0.5.

    Each curve is a list of points {"step", "normal", "q_mean", "q_policy_mean"}; the untrained point
    (step 0) has no learner metrics and so no Q.
    """
    fig, (success_ax, q_ax) = new_figure(11, 4, 2)
    for i, (points, label) in enumerate(zip(curves, labels)):
        colour = f"C{i % 10}"
        if not points:
            continue
        success_ax.plot([p["step"] for p in points], [p["normal"] for p in points], "o-", ms=3, color=colour,
                        label=label)
        for key, style, what in (("q_mean", "-", "data"), ("q_policy_mean", "--", "policy")):
            have = [p for p in points if key in p]
            if have:
                q_ax.plot([p["step"] for p in have], [p[key] for p in have], style, color=colour,
                          label=f"{label}: Q({what})")
    for value in (SUCCESS_TARGET, SUCCESS_HALF):
        success_ax.axhline(value, color="0.6", ls=":", lw=1)
    success_ax.set(xlim=(0, max(1, max_step)), ylim=(-0.02, 1.02), xlabel="learner updates",
                   ylabel="success rate, normal set (0-1)", title="evaluation success")
    q_ax.set(xlim=(0, max(1, max_step)), ylim=(0, v_max), xlabel="learner updates",
             ylabel="Q (discounted return, reward units)", title="critic: Q of data (solid) and policy (dashed)")
    for ax in (success_ax, q_ax):
        ax.grid(alpha=0.3)
    if any(curves):
        success_ax.legend(loc="upper left", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


ONLINE_NAMES = {"demo": "SAC-Demo", "bc": "SAC-BC", "sail": "SAC-SAIL", "fd": "SAC-fD", "r2": "SAC-R2",
                "stir2": "SAC-STIR2"}
ONLINE_COLOURS = {"demo": "tab:gray", "bc": "tab:orange", "sail": "tab:purple", "fd": "tab:blue", "r2": "tab:red",
                  "stir2": "tab:green"}


def online_label(method: str, seeds: int) -> str:
    """'sac-r2-nodemo' -> 'SAC-R2, no demonstrations (1 seed)'."""
    component = method.split("-", 1)[1].replace("-nodemo", "")
    name = ONLINE_NAMES.get(component, method) + (", no demonstrations" if method.endswith("-nodemo") else "")
    return f"{name} ({seeds} seed{'s' if seeds != 1 else ''})"


def online_curves_figure(task: str, grid: np.ndarray, means: Mapping[str, tuple[np.ndarray, int]],
                         threshold: float) -> Figure:
    """Rolling training success (0-1) against updates for one task: each method's mean over its seeds
    (`means`: method -> (values on `grid`, number of seeds)), paler and dashed without demonstrations;
    dashed grey: `threshold`. Minor ticks every 1000 updates, major every 5000."""
    fig, (ax,) = new_figure(7, 4)
    for method, (values, seeds) in sorted(means.items()):
        component = method.split("-", 1)[1].replace("-nodemo", "")
        nodemo = method.endswith("-nodemo")
        ax.plot(grid, values, "--" if nodemo else "-", color=ONLINE_COLOURS.get(component, "black"),
                alpha=0.5 if nodemo else 1.0, label=online_label(method, seeds))
    ax.axhline(threshold, color="0.5", ls="--", lw=0.8, label=f"{threshold:.0%} success")
    ax.set(xlim=(0, float(grid[-1]) if len(grid) else 1.0), ylim=(-0.02, 1.02), xlabel="learner updates",
           ylabel="training success, rolling 100 episodes (0-1)", title=f"{task}: mean over seeds")
    ax.xaxis.set_major_locator(MultipleLocator(5000))
    ax.xaxis.set_minor_locator(MultipleLocator(1000))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    return fig
