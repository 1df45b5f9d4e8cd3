"""Runs algorithms on a task, trials batched, and writes ``results.json`` (DESIGN schema)."""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .search import episode_returns, make_search

__all__ = ["Task", "RunConfig", "run_algorithm", "run_task", "atomic_write_json", "atomic_save"]


@dataclass
class Task:
    """What the runner needs of a task.

    Attributes:
        name: ``"arm"``, ``"bukin"``, ...
        env: has ``episode(theta: (*B, H, d, p)) -> TensorDict [*B, H, T]``.
        action_dim, feature_dim: ``d``, ``p``.
        metrics: maps the mean policy's episode (``[*B, 1, T]``) and the search to per-trial
            metrics ``{name: (*B,)}`` (the return is always added).
        mean0: optional ``(trials, generator) -> (trials, d, p)`` initial means.
        temperature: ``lambda`` of the exponential reward transform, None if the rewards
            are already >= 0.
        on_iteration: optional ``(algo, iteration, search, td) -> None`` hook (figures).
        dtype: of the search's tensors.
    """

    name: str
    env: Any
    action_dim: int
    feature_dim: int
    metrics: Callable[[TensorDictBase, Any], dict[str, Tensor]] = lambda td, search: {}
    mean0: Callable[[int, torch.Generator], Tensor] | None = None
    temperature: float | None = None
    on_iteration: Callable | None = None
    dtype: torch.dtype = torch.float32


@dataclass
class RunConfig:
    """The shared settings of one run (DESIGN's command-line options)."""

    algos: Sequence[str]
    trials: int
    iterations: int
    rollouts: int
    elites: int
    latent_dim: int
    init_variance: float
    seed: int = 0
    device: str = "cpu"
    variance_floor: float = 1e-6
    estep: str = "new-mean"
    extra: dict = field(default_factory=dict)


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write JSON so that an interrupted run leaves the previous complete file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_save(fig_or_fn: Callable[[str], None], path: Path) -> None:
    """Call ``fig_or_fn(tmp_path)`` (e.g. ``fig.savefig``) and move the file into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=path.suffix)
    os.close(fd)
    try:
        fig_or_fn(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _stats(x: Tensor) -> tuple[float, float]:
    x = x.double()
    std = x.std(correction=1) if x.numel() > 1 else torch.zeros(())
    return float(x.mean()), float(std)


def evaluate_mean(task: Task, search) -> dict[str, Tensor]:
    """The mean policy's return and task metrics, per trial ``(*B,)``."""
    td = task.env.episode(search.mean.unsqueeze(-3))  # one rollout per learner: [*B, 1, T]
    out = {"return": episode_returns(td)[..., 0]}
    out.update({k: v.reshape(out["return"].shape) for k, v in task.metrics(td, search).items()})
    return out


def run_algorithm(
    task: Task,
    algo: str,
    cfg: RunConfig,
    *,
    progress: bool = True,
    logger=None,
) -> dict[str, Any]:
    """All trials of one algorithm as one batched program; returns its results entry."""
    from tqdm.auto import tqdm

    g = torch.Generator().manual_seed(cfg.seed)
    mean0 = None if task.mean0 is None else task.mean0(cfg.trials, g).to(cfg.device, task.dtype)
    search = make_search(
        algo,
        action_dim=task.action_dim,
        feature_dim=task.feature_dim,
        batch_shape=(cfg.trials,),
        rollouts=cfg.rollouts,
        elites=cfg.elites,
        init_variance=cfg.init_variance,
        latent_dim=cfg.latent_dim,
        temperature=task.temperature,
        variance_floor=cfg.variance_floor,
        estep=cfg.estep,
        mean0=mean0,
        seed=cfg.seed,
        dtype=task.dtype,
        device=cfg.device,
    )
    history: dict[str, list[float]] = {}
    latent: list[int] = []
    start = time.perf_counter()

    def record(it: int) -> dict[str, Tensor]:
        m = evaluate_mean(task, search)
        for k, v in m.items():
            mu, sd = _stats(v)
            history.setdefault(f"{k}_mean", []).append(mu)
            history.setdefault(f"{k}_std", []).append(sd)
            if logger is not None:
                logger.log_scalar(f"{algo}/{k}_mean", mu, step=it)
        if hasattr(search, "policy") and hasattr(search.policy, "latent_dim"):
            latent.append(int(search.policy.W.shape[-1]))
        return m

    bar = tqdm(range(cfg.iterations), desc=f"{task.name}:{algo}", disable=not progress, leave=False)
    metrics = record(0)
    for it in bar:
        theta = search.ask()
        td = task.env.episode(theta)
        search.tell(td)
        if task.on_iteration is not None:
            task.on_iteration(algo, it + 1, search, td)
        metrics = record(it + 1)
        bar.set_postfix(ret=f"{history['return_mean'][-1]:.3g}")
    bar.close()
    entry: dict[str, Any] = dict(history)
    entry["final"] = {k: v.double().cpu().tolist() for k, v in metrics.items()}
    entry["seconds"] = time.perf_counter() - start
    if latent:
        entry["latent_dim"] = latent
    return entry


def run_task(
    task: Task,
    cfg: RunConfig,
    out: Path,
    *,
    progress: bool = True,
    logger=None,
    after_each: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Run every algorithm of ``cfg`` and write ``out/results.json`` after each one."""
    results: dict[str, Any] = {
        "task": task.name,
        "config": {
            "algos": list(cfg.algos), "trials": cfg.trials, "iterations": cfg.iterations,
            "rollouts": cfg.rollouts, "elites": cfg.elites, "latent_dim": cfg.latent_dim,
            "init_variance": cfg.init_variance, "seed": cfg.seed, "device": cfg.device,
            "variance_floor": cfg.variance_floor, "estep": cfg.estep, **cfg.extra,
        },
        "algorithms": {},
    }
    for algo in cfg.algos:
        results["algorithms"][algo] = run_algorithm(task, algo, cfg, progress=progress, logger=logger)
        atomic_write_json(Path(out) / "results.json", results)
        if after_each is not None:
            after_each(results)
    return results
