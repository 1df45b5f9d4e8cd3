"""The NAO figures (Fig. 4.5-4.8): grids of rendered poses, titled with what each pose achieved.

The images come from the caller (``pose(theta) -> (image, metrics)``, pybullet's
TinyRenderer in :mod:`torch_pepper.tasks.nao`); this module only lays them out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from .curves import pyplot, save_figure

__all__ = ["FIGURE_TRIALS", "FIRST_ITERATIONS", "GRID_ITERATIONS", "plot_pose_figures", "pose_title",
           "save_pose_grid"]

#: Fig. 4.8's iterations.
GRID_ITERATIONS = (1, 5, 10, 15)
#: Fig. 4.7: the poses after the first five iterations.
FIRST_ITERATIONS = (1, 2, 3, 4, 5)
#: How many trials the pose figures show.
FIGURE_TRIALS = 4


def save_pose_grid(path, images: Sequence, titles: Sequence[str] | None = None, ncols: int | None = None,
                   dpi: int = 120) -> Path:
    """Save ``images`` (each ``(H, W, 3)`` uint8, all one size) as a titled grid PNG (atomically)."""
    n = len(images)
    if n == 0:
        raise ValueError("save_pose_grid needs at least one image")
    plt = pyplot()
    ncols = ncols or min(n, 5)
    nrows = math.ceil(n / ncols)
    h, w = images[0].shape[:2]
    fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * w / 100, nrows * h / 100 + 0.3 * nrows),
                             squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < n:
            ax.imshow(images[i])
            if titles is not None and i < len(titles):
                ax.set_title(str(titles[i]), fontsize=8)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=dpi)
    return path


def pose_title(label: str, metrics: Mapping[str, float]) -> str:
    """``"<label>: foot 5.4 cm, 2.0 s"`` (``" fell"`` appended for a fall)."""
    fell = " fell" if metrics["fallen"] else ""
    return f"{label}: foot {100 * metrics['left_foot_height']:.1f} cm, {metrics['held_seconds']:.1f} s{fell}"


def plot_pose_figures(means: Mapping[int, object], out: Path, pose: Callable) -> list[Path]:
    """``final_pose.png`` (Fig. 4.5/4.6), ``first_iterations.png`` (Fig. 4.7), ``grid.png`` (Fig. 4.8).

    Args:
        means: ``{iteration: (trials, 26, p)}`` mean policies, as the task's recorder keeps them.
        out: the folder to write to.
        pose: ``theta (26, p) -> (image (H, W, 3) uint8, {"left_foot_height", "held_seconds",
            "fallen"})`` for one mean policy.

    Returns the paths written (none without means).
    """
    if not means:
        return []
    out = Path(out)

    def figure(name: str, thetas: list, labels: list[str], ncols: int) -> Path:
        shown = [pose(th) for th in thetas]
        return save_pose_grid(out / name, [img for img, _ in shown],
                              [pose_title(lab, m) for lab, (_, m) in zip(labels, shown)], ncols=ncols)

    last = max(means)
    trials = min(FIGURE_TRIALS, means[last].shape[0])
    written = [figure("final_pose.png", [means[last][b] for b in range(trials)],
                      [f"trial {b}, iteration {last}" for b in range(trials)], ncols=trials)]
    its = [i for i in FIRST_ITERATIONS if i in means]
    written.append(figure("first_iterations.png", [means[i][0] for i in its], [f"iteration {i}" for i in its],
                          ncols=len(its)))
    its = [i for i in GRID_ITERATIONS if i in means]
    written.append(figure("grid.png", [means[i][b] for b in range(trials) for i in its],
                          [f"trial {b}, it. {i}" for b in range(trials) for i in its], ncols=len(its)))
    return written
