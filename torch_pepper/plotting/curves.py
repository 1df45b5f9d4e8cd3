"""Figures from ``results.json`` entries: learning curves with their spread (Fig. 4.3/4.4)."""

from __future__ import annotations

from pathlib import Path

from ..names import PEERS
from ..experiment.storage import atomic_save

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
    "pi2": "#8c564b",
    "ars": "#e377c2",
    "snes": "#393b79",
    "pgpe": "#637939",
}

#: the peers are dashed, so that 12 curves stay apart where colours come close
DASHED = frozenset(PEERS)

#: a figure with more algorithms than this splits them into panels (:func:`plot_curves`)
PANEL_LIMIT = 7

#: drawn in every panel of a split figure, as the reference the others are read against
REFERENCES = ("pepper-adaptive", "pepper")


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
    ax.plot(it, mean, color=c, lw=2.4 if name == REFERENCES[0] else 1.6, ls="--" if name in DASHED else "-",
            label=name)
    ax.fill_between(it, mean - std, mean + std, color=c, alpha=0.12, lw=0)


def _iteration_axis(ax) -> None:
    """x label ``iteration``, whole-numbered ticks only."""
    from matplotlib.ticker import MaxNLocator

    ax.set_xlabel("iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _setup(results: dict) -> str:
    """``"<env or task>: N trials, H rollouts per iteration (k best ...)"``: the run, for a title."""
    cfg = results["config"]
    kept = "" if cfg["elites"] is None else f" (the {cfg['elites']} best where an algorithm keeps the best)"
    return f"{cfg.get('env') or results['task']}: {cfg['trials']} trials, {cfg['rollouts']} rollouts per iteration{kept}"


def _panels(algos: list[str]) -> list[tuple[str, list[str]]]:
    """Up to :data:`PANEL_LIMIT` algorithms: one panel. More: the thesis's comparison and
    PePPER's own in one, the peers in the other, each with :data:`REFERENCES`."""
    if len(algos) <= PANEL_LIMIT:
        return [("", algos)]
    peers = [a for a in algos if a in PEERS]
    refs = [a for a in REFERENCES if a in algos]
    own = [a for a in algos if a not in PEERS]
    return [("PePPER and the thesis's baselines", own),
            ("against other methods", [a for a in algos if a in refs or a in peers])]


def plot_curves(results: dict, path: Path, *, metric: str = "return", ylabel: str | None = None) -> None:
    """Fig. 4.3: every algorithm's mean (line) +- std over trials (band), per iteration;
    with more than :data:`PANEL_LIMIT` algorithms, in two panels side by side."""
    plt = pyplot()
    panels = _panels(list(results["algorithms"]))
    fig, axes = plt.subplots(1, len(panels), figsize=(7.5 * len(panels), 4.8), squeeze=False, sharey=True)
    for ax, (title, names) in zip(axes[0], panels):
        for name in names:
            _band(ax, results["algorithms"][name], name, metric)
        _iteration_axis(ax)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8, ncol=1 + len(names) // 6)
    axes[0, 0].set_ylabel(ylabel or f"{metric} of the mean policy")
    fig.suptitle(f"{_setup(results)}\nline: mean over trials, band: +- one standard deviation", fontsize=10)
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
        _iteration_axis(ax)
    for row in axes:
        row[0].set_ylabel(f"{metric} of the mean policy")
    fig.suptitle(f"{_setup(results)}\nline: mean over trials, band: +- one standard deviation", fontsize=10)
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
