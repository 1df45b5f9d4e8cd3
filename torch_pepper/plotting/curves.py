"""Figures from ``results.json`` entries: learning curves with their spread (Fig. 4.3/4.4)."""

from __future__ import annotations

from pathlib import Path

from ..storage import atomic_save

#: one colour per algorithm, the same in every figure
COLORS = {
    "pepper": "#d62728",
    "pepper-isotropic": "#ff9896",
    "power-static": "#7f7f7f",
    "power-diagonal": "#1f77b4",
    "power-full": "#2ca02c",
    "power-joint": "#9467bd",
    "cmaes": "#ff7f0e",
    "pepper-adaptive": "#111111",
    "sep-cmaes": "#bcbd22",
    "pibb": "#17becf",
}


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (figures go to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 120) -> None:
    """Write ``fig`` as a PNG atomically (an interrupted run keeps the last good file), close it."""
    atomic_save(lambda p: fig.savefig(p, dpi=dpi, format="png"), path)
    pyplot().close(fig)


def _band(ax, entry: dict, name: str, metric: str = "return") -> None:
    import numpy as np

    mean, std = np.asarray(entry[f"{metric}_mean"]), np.asarray(entry[f"{metric}_std"])
    it = np.arange(len(mean))
    c = COLORS.get(name)
    ax.plot(it, mean, color=c, lw=1.8, label=name)
    ax.fill_between(it, mean - std, mean + std, color=c, alpha=0.18, lw=0)


def plot_curves(results: dict, path: Path, *, metric: str = "return", ylabel: str | None = None) -> None:
    """Fig. 4.3: every algorithm's mean (line) +- std over trials (band), per iteration."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    for name, entry in results["algorithms"].items():
        _band(ax, entry, name, metric)
    cfg = results["config"]
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel or f"{metric} of the mean policy")
    best = "default elites" if cfg["elites"] is None else f"{cfg['elites']} best"
    ax.set_title(f"{results['task']}: {cfg['trials']} trials, {cfg['rollouts']} rollouts, {best}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def plot_pairs(results: dict, path: Path, *, lead: str = "pepper", metric: str = "return") -> None:
    """Fig. 4.4: ``lead`` against each other algorithm, one panel each."""
    plt = pyplot()
    algos = results["algorithms"]
    others = [a for a in algos if a != lead]
    if lead not in algos or not others:
        return
    cols = min(3, len(others))
    rows = -(-len(others) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False, sharey=True)
    for ax in axes.flat:
        ax.set_visible(False)
    for ax, other in zip(axes.flat, others):
        ax.set_visible(True)
        _band(ax, algos[lead], lead, metric)
        _band(ax, algos[other], other, metric)
        ax.set_title(f"{lead} vs {other}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
        ax.set_xlabel("iteration")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_latent_dims(results: dict, path: Path) -> bool:
    """The latent dimension per iteration (mean over trials) of every algorithm whose
    dimension changed (``latent_dim="auto"``); returns False (and writes nothing) if none did."""
    changing = {k: e["latent_dim"] for k, e in results["algorithms"].items()
                if len(set(e.get("latent_dim", []))) > 1}
    if not changing:
        return False
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.4))
    for name, dims in changing.items():
        ax.plot(range(len(dims)), dims, color=COLORS.get(name), lw=1.8, label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("latent dimension (mean over trials)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    return True


def results_table(results: dict, iterations=(1, 10, 19, 50, 100, 200), metric: str = "return") -> str:
    """A markdown table of ``metric`` mean +- std over trials at the given iterations."""
    algos = results["algorithms"]
    its = [i for i in iterations if all(i < len(e[f"{metric}_mean"]) for e in algos.values())]
    lines = ["| algorithm | " + " | ".join(f"it. {i}" for i in its) + " |",
             "|---|" + "---|" * len(its)]
    for name, e in algos.items():
        cells = [f"{e[f'{metric}_mean'][i]:.2f} +- {e[f'{metric}_std'][i]:.2f}" for i in its]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
