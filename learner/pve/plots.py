"""Figures of an encoder's training, on matplotlib's Agg canvas (the reward models' `save_png`).

`loss_curve` draws each of eq. 6.5's terms (train per step, smoothed, and validation); `predictions`
puts ground truth beside the decoders' outputs for a few held-out frames: per camera a row of RGB, the
segmentation (truth, prediction), depth (truth, prediction), the object-masked RGB (truth, prediction)
and the unmasked auto-encoding. Each takes numbers and returns a Figure, so tests can read it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from learner.pve.losses import LOSS_NAMES

CLASS_COLOURS = ListedColormap(["#d0e4f7", "#8c8c8c", "#c8a46e", "#3b6fb6", "#e3a21a", "#d62728"])
"""background, floor_walls, table, robot, gripper, objects."""


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if len(values) < window or window < 2:
        return values
    return np.convolve(values, np.ones(window) / window, mode="valid")


def loss_curve(train: Sequence[dict], val: Sequence[dict], lambdas: dict[str, float]) -> Figure:
    """One panel per loss of LOSS_NAMES (log y): the training batches' (moving mean of 20) and validation."""
    fig = Figure(figsize=(3.0 * len(LOSS_NAMES), 2.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(LOSS_NAMES), squeeze=False)[0]
    steps = np.array([r["step"] for r in train])
    for ax, name in zip(axes, LOSS_NAMES):
        y = np.array([r[name] for r in train])
        window = min(20, max(1, len(y) // 5))
        ax.plot(steps[window - 1:] if len(y) >= window else steps, _smooth(y, window), label="train", lw=1)
        if val:
            ax.plot([r["step"] for r in val], [r[name] for r in val], "o-", ms=3, label="validation")
        weight = f" (x{lambdas[name]:g} in total)" if name in lambdas else ""
        ax.set_title(name + weight, fontsize=9)
        ax.set_xlabel("step")
        if (y > 0).all():
            ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    return fig


def predictions(cameras: Sequence[str], rgb: np.ndarray, segmentation: np.ndarray, depth: np.ndarray,
                predicted: dict[str, np.ndarray], object_class: int, depth_clip_m: float) -> Figure:
    """For F frames and K cameras: rgb uint8 (F, K, 3, S, S), segmentation (F, K, S, S), depth (F, K, S, S)
    and `predicted` {"segmentation": logits (F, K, C, S, S), "depth": (F, K, S, S), "rgb": (F, K, 3, S, S)
    in [0, 1]} -> a grid, one row per (frame, camera)."""
    titles = ("RGB", "segmentation", "predicted", "depth (m)", "predicted", "objects' RGB", "predicted (true mask)",
              "auto-encoding, unmasked")
    frames, k = rgb.shape[:2]
    fig = Figure(figsize=(1.5 * len(titles), 1.6 * frames * k), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(frames * k, len(titles), squeeze=False)
    vmax = float(min(depth_clip_m, max(np.percentile(depth, 99), 1e-3)))
    for f in range(frames):
        for c in range(k):
            row = axes[f * k + c]
            image = rgb[f, c].transpose(1, 2, 0)
            mask = (segmentation[f, c] == object_class)[..., None]
            pred_rgb = predicted["rgb"][f, c].transpose(1, 2, 0)
            panels = [(image, {}), (segmentation[f, c], {"cmap": CLASS_COLOURS, "vmin": 0, "vmax": 5}),
                      (predicted["segmentation"][f, c].argmax(0), {"cmap": CLASS_COLOURS, "vmin": 0, "vmax": 5}),
                      (depth[f, c], {"cmap": "viridis", "vmin": 0, "vmax": vmax}),
                      (predicted["depth"][f, c], {"cmap": "viridis", "vmin": 0, "vmax": vmax}),
                      (image * mask, {}), ((pred_rgb * mask * 255).astype(np.uint8), {}),
                      ((pred_rgb * 255).astype(np.uint8), {})]
            for ax, (img, kw) in zip(row, panels):
                ax.imshow(img, interpolation="nearest", **kw)
                ax.set_xticks([])
                ax.set_yticks([])
            row[0].set_ylabel(f"{cameras[c]}", fontsize=8)
    for ax, title in zip(axes[0], titles):
        ax.set_title(title, fontsize=8)
    return fig
