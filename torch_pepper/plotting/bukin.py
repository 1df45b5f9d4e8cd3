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
    xs, ys = torch.linspace(-15, -5, 300), torch.linspace(-3, 3, 200)
    X, Y = torch.meshgrid(xs, ys, indexing="xy")
    Fv = bukin6(torch.stack([X, Y], -1))  # (200, 300)
    its = sorted(frames)
    cols = 4
    rows = math.ceil(len(its) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.1 * rows), squeeze=False, sharex=True, sharey=True)
    for ax in axes.flat:
        ax.set_visible(False)
    for ax, it in zip(axes.flat, its):
        fr = frames[it]
        ax.set_visible(True)
        ax.contourf(X, Y, Fv, levels=30, cmap="viridis")
        s = torch.tensor(fr["samples"])
        ax.scatter(s[:, 0], s[:, 1], marker="x", c="white", s=30, linewidths=1.2, label="selected samples")
        m = torch.tensor(fr["mean"])
        if fr["direction"] is not None:
            w = 10.0 * torch.tensor(fr["direction"])
            ax.plot([m[0] - w[0], m[0] + w[0]], [m[1] - w[1], m[1] + w[1]], c="k", lw=2, label="principal component x10")
        ax.scatter([m[0]], [m[1]], marker="*", c="red", s=160, edgecolors="k", zorder=5, label="mean")
        ax.scatter([BUKIN_OPTIMUM[0]], [BUKIN_OPTIMUM[1]], c="red", s=40, zorder=5, label="optimum (-10, 1)")
        ax.set_xlim(-15, -5)
        ax.set_ylim(-3, 3)
        ax.set_title(f"iteration {it}")
    axes.flat[0].legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
