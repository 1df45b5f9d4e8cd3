"""The loop of one algorithm: ask for rollouts, play them, tell the update, evaluate the
mean policy (:func:`run_algorithm`, :func:`evaluate_mean`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..search import REGISTRY, Search, SearchSettings, episode_returns
from .config import RunConfig
from .results import stats
from .task import Task, evaluation

__all__ = ["evaluate_mean", "run_algorithm"]


def evaluate_mean(task: Task, search: Search) -> dict[str, Tensor]:
    """The mean policy's return (the mean over its episodes) and task metrics, per trial
    ``(*B,)``, from the episode source's evaluation (:func:`~torch_pepper.experiment.task.evaluation`)."""
    td = evaluation(task.env, search.mean)  # [*B, N, T]
    out = {"return": episode_returns(td).mean(-1)}
    out.update({k: v.reshape(out["return"].shape) for k, v in task.metrics(td, search).items()})
    return out


def _rng_state() -> dict:
    import numpy as np

    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}


def _set_rng_state(state: dict) -> None:
    import numpy as np

    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # pycma samples from numpy's global generator


def _trial_range(algo: str, cfg: RunConfig, trials: tuple[int, int] | None) -> tuple[int, int]:
    lo, hi = (0, cfg.trials) if trials is None else trials
    if trials is not None and (REGISTRY[algo].batched or not 0 <= lo < hi <= cfg.trials):
        raise ValueError(f"trials={trials}: only an algorithm with independent learners (batched=False) runs a "
                         f"range of trials, within 0..{cfg.trials}")
    return lo, hi


def build_search(task: Task, algo: str, cfg: RunConfig, lo: int, hi: int) -> Search:
    """The search of ``algo`` for the trials ``lo..hi-1`` of ``cfg`` (learner ``b`` is trial
    ``lo + b``, seeded ``cfg.seed + lo`` for the range), with the options of ``cfg`` that
    ``algo`` declares and the task's credit."""
    if cfg.latent_dim is None or cfg.init_variance is None:
        raise ValueError("RunConfig.latent_dim and init_variance must be set before a run (None is a task's "
                         "placeholder for a value it derives from the env)")
    g = torch.Generator().manual_seed(cfg.seed)
    mean0 = None if task.mean0 is None else task.mean0(cfg.trials, g)[lo:hi].to(cfg.device, task.dtype)
    settings = SearchSettings(action_dim=task.action_dim, feature_dim=task.feature_dim, batch_shape=(hi - lo,),
                              rollouts=cfg.rollouts, elites=cfg.elites, init_variance=cfg.init_variance, mean0=mean0,
                              seed=cfg.seed + lo, dtype=task.dtype, device=cfg.device)
    entry = REGISTRY[algo]
    return entry.build(settings, entry.options_from(dict(cfg.search_options(), credit=task.credit)))


@dataclass
class Curves:
    """What one algorithm's run records at every iteration (index 0: the initial mean policy):
    ``history`` (``"<metric>_mean"``/``"_std"`` over trials), ``latent`` (the mean latent
    dimension, where it can change), ``per_trial`` (every metric's per-trial values, kept
    for a range of trials so that :func:`~torch_pepper.experiment.merge_trials` can rebuild
    all trials' statistics) and ``final`` (the last iteration's per-trial values)."""

    keep_trials: bool = False
    history: dict[str, list[float]] = field(default_factory=dict)
    latent: list[float] = field(default_factory=list)
    per_trial: dict[str, list[list[float]]] = field(default_factory=dict)
    final: dict[str, list[float]] = field(default_factory=dict)

    def record(self, task: Task, search: Search, algo: str, it: int, logger=None) -> None:
        m = evaluate_mean(task, search)
        for k, v in m.items():
            mu, sd = stats(v)
            self.history.setdefault(f"{k}_mean", []).append(mu)
            self.history.setdefault(f"{k}_std", []).append(sd)
            if logger is not None:
                logger.log_scalar(f"{algo}/{k}_mean", mu, step=it)
        dims = search.latent_dims
        if dims is not None:
            self.latent.append(float(dims.double().mean()))  # mean over trials
        self.final = {k: v.double().cpu().tolist() for k, v in m.items()}
        if self.keep_trials:
            for k, v in self.final.items():
                self.per_trial.setdefault(k, []).append(v)

    def state(self) -> dict:
        return {"history": self.history, "latent": self.latent, "per_trial": self.per_trial, "final": self.final}

    def load(self, state: dict) -> None:
        self.history, self.latent, self.final = state["history"], state["latent"], state["final"]
        self.per_trial = state.get("per_trial", {})

    def entry(self, algo: str, task: Task, seconds: float) -> dict[str, Any]:
        """The algorithm's ``results.json`` entry."""
        entry: dict[str, Any] = dict(self.history)
        entry["final"] = self.final
        entry["seconds"] = seconds
        if self.latent:
            entry["latent_dim"] = self.latent
        if REGISTRY[algo].credit:
            entry["credit"] = REGISTRY[algo].credit_for(task.credit)  # from the task, not in the config
        if self.keep_trials:
            entry["per_trial"] = self.per_trial
        return entry


def run_algorithm(
    task: Task,
    algo: str,
    cfg: RunConfig,
    *,
    progress: bool = True,
    logger=None,
    resume: dict | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    report: Callable[[int], None] | None = None,
    trials: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """All trials of one algorithm as one batched program; returns its results entry.

    ``checkpoint(state)`` is called after every iteration with everything needed to go on
    (search state, RNG states, curves); ``resume`` is such a state to continue from. The
    task's hook is the caller's to checkpoint (:func:`~torch_pepper.experiment.run_task`
    does). ``report(iteration)`` is called after every iteration (a progress display in
    another process).

    ``trials=(start, stop)`` runs only those of ``cfg.trials`` trials, for an algorithm whose
    learners are independent (``Algorithm.batched=False``: learner ``b`` seeded ``s + b``);
    the entry then also holds ``"per_trial"`` (every metric's per-trial values at every
    iteration), from which :func:`~torch_pepper.experiment.merge_trials` rebuilds the entry
    of all trials.
    """
    from tqdm.auto import tqdm

    lo, hi = _trial_range(algo, cfg, trials)
    search = build_search(task, algo, cfg, lo, hi)
    hook = task.on_iteration
    curves = Curves(keep_trials=trials is not None)
    done, spent = 0, 0.0
    if resume is not None:
        search.load_state_dict(resume["search"])
        _set_rng_state(resume["rng"])
        curves.load(resume)
        done, spent = resume["iteration"], resume["seconds"]
    start = time.perf_counter() - spent

    def save(it: int) -> None:
        if checkpoint is not None:
            checkpoint({"algo": algo, "iteration": it, "search": search.state_dict(), "rng": _rng_state(),
                        **curves.state(), "seconds": time.perf_counter() - start})

    if resume is None:
        if getattr(hook, "start", None) is not None:  # optional: IterationHook has it
            hook.start(algo)
        curves.record(task, search, algo, 0, logger)
        save(0)
    bar = tqdm(range(done, cfg.iterations), desc=f"{task.name}:{algo}", disable=not progress,
               leave=False, initial=done, total=cfg.iterations)
    for it in bar:
        td = task.env.episode(search.ask())
        search.tell(td)
        if hook is not None:
            hook(algo, it + 1, search, td)
        curves.record(task, search, algo, it + 1, logger)
        save(it + 1)
        bar.set_postfix(ret=f"{curves.history['return_mean'][-1]:.3g}")
        if report is not None:
            report(it + 1)
    bar.close()
    return curves.entry(algo, task, time.perf_counter() - start)
