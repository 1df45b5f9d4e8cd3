"""The NAO figures (Fig. 4.5-4.8): grids of rendered poses, titled with what each pose achieved.

The images come from the caller (``pose(theta) -> (image, metrics)``, pybullet's
TinyRenderer in :mod:`torch_pepper.tasks.nao`); this module only lays them out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from .curves import COLORS, DASHED, pyplot, save_figure

__all__ = ["FIGURE_TRIALS", "FIRST_ITERATIONS", "GRID_ITERATIONS", "plot_pose_figures", "plot_successes",
           "pose_title", "save_pose_grid", "success_counts", "wilson_interval"]

#: Fig. 4.8's iterations.
GRID_ITERATIONS = (1, 5, 10, 15)
#: Fig. 4.7: the poses after the first five iterations.
FIRST_ITERATIONS = (1, 2, 3, 4, 5)
#: How many trials the pose figures show.
FIGURE_TRIALS = 4


def save_pose_grid(path, images: Sequence, titles: Sequence[str] | None = None, ncols: int | None = None,
                   dpi: int = 120, suptitle: str | None = None) -> Path:
    """Save ``images`` (each ``(H, W, 3)`` uint8, all one size) as a titled grid PNG (atomically),
    with ``suptitle`` above it if given."""
    n = len(images)
    if n == 0:
        raise ValueError("save_pose_grid needs at least one image")
    plt = pyplot()
    ncols = ncols or min(n, 5)
    nrows = math.ceil(n / ncols)
    h, w = images[0].shape[:2]
    fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * w / 100, nrows * h / 100 + 0.45 * nrows),
                             squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < n:
            ax.imshow(images[i])
            if titles is not None and i < len(titles):
                ax.set_title(str(titles[i]), fontsize=8)
    if suptitle is not None:
        fig.suptitle(suptitle, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=dpi)
    return path


def pose_title(label: str, metrics: Mapping[str, float]) -> str:
    """``"<label>\\nleft sole 5.4 cm up, held 2.0 s"``, or ``"<label>\\nfell"`` (a fallen robot's
    sole height says nothing): two lines, so that the titles of side-by-side panels stay apart.

    >>> pose_title("trial 0", {"left_foot_height": -0.0004, "held_seconds": 0.0, "fallen": False})
    'trial 0\\nleft sole 0.0 cm up, held 0.0 s'
    """
    if metrics["fallen"]:
        return f"{label}\nfell"
    cm = round(100 * metrics["left_foot_height"], 1) + 0.0  # + 0.0: no "-0.0"
    return f"{label}\nleft sole {cm:.1f} cm up, held {metrics['held_seconds']:.1f} s"


def plot_pose_figures(means: Mapping[int, object], out: Path, pose: Callable, algo: str) -> list[Path]:
    """``final_pose.png`` (Fig. 4.5/4.6), ``first_iterations.png`` (Fig. 4.7), ``grid.png`` (Fig. 4.8),
    each titled with ``algo``, the algorithm whose mean policies they show.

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
                              [pose_title(lab, m) for lab, (_, m) in zip(labels, shown)], ncols=ncols,
                              suptitle=f"NAO, {algo}: mean policies")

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


def wilson_interval(successes, n: int, z: float = 1.96):
    """The Wilson score interval (95 % at ``z = 1.96``) of a success share: ``successes`` of
    ``n`` trials (a number or an array of them) -> ``(low, high)`` arrays in [0, 1].

    Unlike mean +- std of 0/1 outcomes it stays within [0, 1] and is not empty at 0 of n.

    >>> [round(float(x), 3) for x in wilson_interval(0, 10)]
    [0.0, 0.278]
    """
    import numpy as np

    k = np.asarray(successes, dtype=np.float64)
    share = k / n
    centre = (share + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(share * (1 - share) / n + z * z / (4 * n * n))
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def success_counts(entry: Mapping, trials: int) -> dict[str, int]:
    """How many of ``trials`` trials' mean policies succeed after each iteration (``"0"`` =
    before any update), from a results entry's per-iteration ``success_mean``."""
    return {str(i): round(share * trials) for i, share in enumerate(entry.get("success_mean", []))}


def plot_successes(runs: Sequence[Mapping], path, *, algos: Sequence[str] | None = None,
                   mark: int | None = 5) -> Path:
    """The share of trials whose mean policy succeeds after each iteration, per algorithm:
    the share over every trial of ``runs`` (the ``results.json`` dicts of ``torch-pepper nao``
    runs, e.g. one per seed: each entry's ``"successes"``, or where a run stopped before
    writing them its :func:`success_counts`) as a line, its 95 % Wilson
    interval (:func:`wilson_interval`) as the band; below it, where the entries have
    ``fallen_mean``, the share of mean policies that fell. ``mark``: a dotted line at that
    iteration (the thesis's first policy, learned within 5). Written atomically; returns ``path``.
    """
    import numpy as np

    runs = list(runs)
    if not runs:
        raise ValueError("plot_successes needs the results of at least one run")
    names = list(algos) if algos is not None else list(dict.fromkeys(a for r in runs for a in r["algorithms"]))
    plt = pyplot()
    fig, (ax, low_ax) = plt.subplots(2, 1, figsize=(6.4, 4.8), sharex=True, height_ratios=(3, 1))
    seeds = sorted({r["config"].get("seed") for r in runs})
    drawn = 0
    for name in names:
        counted = [(r, r["algorithms"].get(name, {}).get("successes")
                    or success_counts(r["algorithms"].get(name, {}), r["config"]["trials"])) for r in runs]
        have = [r for r, c in counted if c]
        if not have:
            continue
        per_run = [{int(i): n for i, n in c.items()} for _, c in counted if c]
        its = sorted(set.intersection(*(set(h) for h in per_run)))  # the iterations every run recorded
        counts = np.array([sum(h[i] for h in per_run) for i in its], dtype=np.float64)
        n = sum(r["config"]["trials"] for r in have)
        low, high = wilson_interval(counts, n)
        c = COLORS.get(name)
        ax.plot(its, counts / n, color=c, lw=2, ls="--" if name in DASHED else "-",
                marker="." if len(its) < 12 else None, label=f"{name} ({n} trials)")
        ax.fill_between(its, low, high, color=c, alpha=0.15, lw=0)
        if all("fallen_mean" in r["algorithms"][name] for r in have):
            length = min(len(r["algorithms"][name]["fallen_mean"]) for r in have)
            fell = sum(np.asarray(r["algorithms"][name]["fallen_mean"][:length]) * r["config"]["trials"]
                       for r in have)  # mean policies fallen, per iteration
            low_ax.plot(np.arange(length), fell / n, color=c, lw=1.5, ls="--" if name in DASHED else "-")
        drawn += 1
    if not drawn:
        plt.close(fig)
        raise ValueError("none of these runs has per-iteration success counts (\"successes\" or \"success_mean\" in "
                         "results.json) "
                         "for the algorithms asked for")
    if mark is not None:
        for a in (ax, low_ax):
            a.axvline(mark, color="0.5", ls=":", lw=1, label=f"iteration {mark}: the thesis's first lift")
    low_ax.set_xlabel(f"iteration ({runs[0]['config']['rollouts']} rollouts each)")
    low_ax.set_ylabel("fallen", fontsize=8)
    low_ax.set_ylim(-0.02, max(0.5, low_ax.get_ylim()[1]))
    low_ax.grid(alpha=0.3)
    ax.set_ylabel("share of trials standing on one leg")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"NAO: mean policy lifts the left sole >= 3 cm for >= 1 s "
                 f"(seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))})", fontsize=9)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path)
    return path
