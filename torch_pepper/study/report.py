"""What a study has learnt, read from its storage: :func:`history` (the mean after every
update and every iteration's told returns), :func:`status`, :func:`export` (``results.json``
and ``policies.pt``, as the other commands write them) and :func:`plot` (the learning curve).

The learning curve of a study is that of its rollouts: iteration ``i``'s entry is the mean
and standard deviation of the returns told for the ``H`` rollouts drawn around the mean
after ``i`` updates (index 0: around the initial mean). A robot does not play the mean
policy itself; where a simulator can, :func:`history`'s ``means`` are what it evaluates
(``export(..., evaluate=f)`` records ``f(mean)`` as the return of the mean policy instead).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .records import FAIL_REASON, ITERATION, MEAN, REWARDS, SLOT, UPDATED_TO

__all__ = ["export", "history", "plot", "status"]


def _stats(values: list[float]) -> tuple[float, float]:
    if not values:
        return math.nan, math.nan
    mu = sum(values) / len(values)
    return mu, math.sqrt(sum((v - mu) ** 2 for v in values) / len(values))


def history(study) -> dict[str, Any]:
    """``{"means": [M_0, M_1, ...] (d x p lists, M_i after i updates), "returns": [[...], ...]
    (the told returns of iteration i's rollouts, slot order), "failed": n, "pending": n}``."""
    from optuna.trial import TrialState

    spec = study.spec
    means = [spec.mean0 and [list(r) for r in spec.mean0] or [[0.0] * spec.bases for _ in range(spec.action_dim)]]
    told: dict[int, dict[int, float]] = {}
    failed = pending = 0
    it = study.progress()["iteration"]
    for t in study.storage.get_all_trials(study.study_id, deepcopy=False):
        a = t.user_attrs
        if ITERATION not in a:
            continue
        if MEAN in a:
            means.append((a[UPDATED_TO], a[MEAN]))
        if REWARDS in a and t.state != TrialState.FAIL:
            told.setdefault(a[ITERATION], {})[a[SLOT]] = float(sum(a[REWARDS]))
        elif t.state == TrialState.FAIL or FAIL_REASON in a:
            failed += 1
        elif t.state == TrialState.RUNNING and a[ITERATION] == it:
            pending += 1
    later = [m for _, m in sorted(means[1:], key=lambda x: x[0])]
    returns = [[told[i][h] for h in sorted(told[i])] for i in range(it + 1) if i in told]
    return {"means": [means[0], *later], "returns": returns, "failed": failed, "pending": pending}


def status(study) -> dict[str, Any]:
    """``{"study", "algo", "iteration", "told", "pending", "failed", "rollouts", "return_mean",
    "return_std", "best"}``: the current iteration, its told and pending rollouts, and the
    returns of every iteration so far."""
    h = history(study)
    progress = study.progress()
    means = [_stats(r) for r in h["returns"]]
    flat = [v for r in h["returns"] for v in r]
    return {"study": study.name, "algo": study.spec.algo, "iteration": progress["iteration"],
            "told": len(progress["told"]), "pending": h["pending"], "failed": h["failed"],
            "rollouts": study.spec.rollouts, "return_mean": [m for m, _ in means], "return_std": [s for _, s in means],
            "best": max(flat) if flat else None}


def export(study, out: Path, *, evaluate: Callable[[list], float] | None = None) -> dict:
    """Write ``out/results.json`` (``{"task": "study", "config", "algorithms": {algo: {...}}}``,
    the format of the other commands: per iteration ``return_mean``/``return_std``,
    ``final``, ``seconds``; and ``means``) and, for time features, ``out/policies.pt``, which
    :func:`torch_pepper.load_policy` reads. ``evaluate(mean)`` (a ``d x p`` list -> the mean
    policy's return), if given, makes the curve the mean policy's as in the other commands.
    Returns the results dict. Both files are written atomically."""
    from ..experiment.storage import atomic_save, atomic_write_json

    h = history(study)
    spec = study.spec
    if evaluate is not None:
        curve = [(float(evaluate(m)), 0.0) for m in h["means"]]
    else:
        curve = [_stats(r) for r in h["returns"]]
    trials = study.storage.get_all_trials(study.study_id, deepcopy=False)
    starts = [t.datetime_start.timestamp() for t in trials if t.datetime_start is not None]
    entry = {"return_mean": [m for m, _ in curve], "return_std": [s for _, s in curve],
             "final": {"return": [curve[-1][0] if curve else None]},
             "seconds": (time.time() - min(starts)) if starts else 0.0, "means": h["means"],
             "returns": h["returns"], "curve": "mean policy" if evaluate is not None else "rollouts"}
    results = {"task": "study", "config": {**spec.to_dict(), "study": study.name, "trials": 1,
                                           "algos": [spec.algo]}, "algorithms": {spec.algo: entry}}
    out = Path(out)
    atomic_write_json(out / "results.json", results)
    if spec.features is None:
        import torch

        policy = _policy_entry(spec, h["means"][-1])
        atomic_save(lambda p: torch.save({spec.algo: policy}, p), out / "policies.pt")
    return results


def _policy_entry(spec, mean: list) -> dict:
    """The ``policies.pt`` entry of the final mean (one trial), time features of ``T`` steps."""
    import torch

    bounds = None
    if spec.low is not None or spec.high is not None:
        inf = float("inf")
        low = spec.low or (-inf,) * spec.action_dim
        high = spec.high or (inf,) * spec.action_dim
        bounds = (torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64))
    return {"mean": torch.tensor([mean], dtype=torch.float64), "features": "time", "max_steps": spec.steps,
            "num_features": spec.bases, "observation_keys": (), "loc": None, "scale": None,
            "action_shape": (spec.action_dim,), "action_dtype": spec.torch_dtype, "bounds": bounds,
            "env": "study", "final_seeds": [None]}


def plot(study, path: Path) -> Path:
    """The learning curve as a PNG at ``path``: every told return (dots) and each
    iteration's mean with its standard deviation (line and band), written atomically."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..experiment.storage import atomic_save

    h = history(study)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for i, r in enumerate(h["returns"]):
        ax.scatter([i] * len(r), r, s=8, color="0.6", alpha=0.6, lw=0, label="rollouts" if i == 0 else None)
    stats = [_stats(r) for r in h["returns"]]
    x = list(range(len(stats)))
    mu = [m for m, _ in stats]
    ax.plot(x, mu, color="C0", marker="o", ms=3, label="mean of the iteration's rollouts")
    ax.fill_between(x, [m - s for m, s in stats], [m + s for m, s in stats], color="C0", alpha=0.2, lw=0)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("iteration (update)")
    ax.set_ylabel("return")
    ax.set_title(f"study {study.name}: {study.spec.algo}, H = {study.spec.rollouts}")
    ax.grid(alpha=0.3)
    if stats:
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    atomic_save(lambda p: fig.savefig(p), Path(path))
    plt.close(fig)
    return Path(path)
