"""The Bukin figure: PePPER's search on the sixth Bukin function, panel by panel (Fig. 4.10)."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ..envs.bukin import BUKIN_OPTIMUM, bukin6
from .curves import pyplot, save_figure

__all__ = ["plot_fig410"]


def plot_fig410(frames: dict[int, dict], path: Path, title: str = "PePPER on the sixth Bukin function") -> None:
    """Fig. 4.10: per recorded iteration, f's contour, the mean (red star), the principal
    direction x10 (black line), the selected samples (white crosses) and the optimum (red dot).

    Args:
        frames: ``{iteration: {"mean": [x, y], "direction": [dx, dy] or None,
            "samples": [[x, y], ...]}}``, one panel per iteration (four per row).
        path: the PNG's path (written atomically).
        title: the figure's title.
    """
    plt = pyplot()
    its = sorted(frames)
    # one window for every panel: the thesis's [-15, -5] x [-3, 3], widened to every mean and sample
    pts = torch.tensor([BUKIN_OPTIMUM] + [p for it in its for p in [frames[it]["mean"], *frames[it]["samples"]]],
                       dtype=torch.float64)  # (N, 2)
    low = torch.minimum(pts.min(0).values, torch.tensor([-15.0, -3.0], dtype=torch.float64))
    high = torch.maximum(pts.max(0).values, torch.tensor([-5.0, 3.0], dtype=torch.float64))
    low, high = low - 0.05 * (high - low), high + 0.05 * (high - low)
    xs = torch.linspace(float(low[0]), float(high[0]), 300, dtype=torch.float64)
    ys = torch.linspace(float(low[1]), float(high[1]), 200, dtype=torch.float64)
    X, Y = torch.meshgrid(xs, ys, indexing="xy")
    Fv = bukin6(torch.stack([X, Y], -1))  # (200, 300)
    cols = 4
    rows = math.ceil(len(its) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols + 1, 3.1 * rows + 0.4), squeeze=False, sharex=True,
                             sharey=True, layout="constrained")
    for ax in axes.flat:
        ax.set_visible(False)
    for ax, it in zip(axes.flat, its):
        fr = frames[it]
        ax.set_visible(True)
        filled = ax.contourf(X, Y, Fv, levels=30, cmap="viridis")
        s = torch.tensor(fr["samples"])
        ax.scatter(s[:, 0], s[:, 1], marker="x", c="white", s=30, linewidths=1.2, label="selected samples")
        m = torch.tensor(fr["mean"])
        if fr["direction"] is not None:
            w = 10.0 * torch.tensor(fr["direction"])
            ax.plot([m[0] - w[0], m[0] + w[0]], [m[1] - w[1], m[1] + w[1]], c="k", lw=2, label="principal component x10")
        ax.scatter([BUKIN_OPTIMUM[0]], [BUKIN_OPTIMUM[1]], c="red", s=40, zorder=5, label="optimum (-10, 1)")
        ax.scatter([m[0]], [m[1]], marker="*", c="red", s=160, edgecolors="white", zorder=6, label="mean")
        ax.set_xlim(float(low[0]), float(high[0]))
        ax.set_ylim(float(low[1]), float(high[1]))
        ax.set_title(f"iteration {it}: f(mean) = {float(bukin6(m.to(torch.float64))):.3g}", fontsize=10)
    for ax in axes[-1]:
        ax.set_xlabel("x")
    for ax in axes[:, 0]:
        ax.set_ylabel("y")
    axes.flat[0].legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.colorbar(filled, ax=axes, shrink=0.9, label="f(x, y) = 100 sqrt|y - 0.01 x^2| + 0.01 |x + 10|")
    fig.suptitle(title)
    save_figure(fig, path, dpi=110)
