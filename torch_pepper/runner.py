"""Runs algorithms on a task, trials batched, and writes ``results.json`` (DESIGN schema)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .search import episode_returns, make_search
from .storage import atomic_save, atomic_write_json, load_checkpoint

__all__ = ["Task", "RunConfig", "run_algorithm", "run_task"]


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
        credit: ``pepper-adaptive``'s REPS credit, ``"episode"`` or ``"features"`` (only for
            tasks where a step's reward depends on that step's action alone), see
            :func:`~torch_pepper.search.make_search`.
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
    credit: str = "episode"


@dataclass
class RunConfig:
    """The shared settings of one run (DESIGN's command-line options)."""

    algos: Sequence[str]
    trials: int
    iterations: int
    rollouts: int
    elites: int
    latent_dim: int | str
    init_variance: float
    seed: int = 0
    device: str = "cpu"
    variance_floor: float = 1e-6
    estep: str = "new-mean"
    checkpoint_every: float = 2.0  # seconds between checkpoints; 0 = after every iteration
    extra: dict = field(default_factory=dict)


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


def _rng_state() -> dict:
    import numpy as np

    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}


def _set_rng_state(state: dict) -> None:
    import numpy as np

    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # pycma samples from numpy's global generator


def run_algorithm(
    task: Task,
    algo: str,
    cfg: RunConfig,
    *,
    progress: bool = True,
    logger=None,
    resume: dict | None = None,
    checkpoint: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """All trials of one algorithm as one batched program; returns its results entry.

    ``checkpoint(state)`` is called after every iteration with everything needed to go on
    (search state, RNG states, history); ``resume`` is such a state to continue from.
    """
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
        credit=task.credit,
        mean0=mean0,
        seed=cfg.seed,
        dtype=task.dtype,
        device=cfg.device,
    )
    hook = task.on_iteration
    history: dict[str, list[float]] = {}
    latent: list[int] = []
    done, spent = 0, 0.0
    if resume is not None:
        search.load_state_dict(resume["search"])
        _set_rng_state(resume["rng"])
        history, latent = resume["history"], resume["latent"]
        done, spent = resume["iteration"], resume["seconds"]
        if hook is not None and hasattr(hook, "load_state_dict"):
            hook.load_state_dict(resume["hook"])
    start = time.perf_counter() - spent

    def record(it: int) -> dict[str, Tensor]:
        m = evaluate_mean(task, search)
        for k, v in m.items():
            mu, sd = _stats(v)
            history.setdefault(f"{k}_mean", []).append(mu)
            history.setdefault(f"{k}_std", []).append(sd)
            if logger is not None:
                logger.log_scalar(f"{algo}/{k}_mean", mu, step=it)
        if hasattr(search, "policy") and hasattr(search.policy, "active_latent_dims"):
            latent.append(float(search.policy.active_latent_dims.double().mean()))  # mean over trials
        return {k: v.double().cpu().tolist() for k, v in m.items()}

    def save(it: int, final: dict) -> None:
        if checkpoint is not None:
            checkpoint({
                "algo": algo, "iteration": it, "search": search.state_dict(), "rng": _rng_state(),
                "history": history, "latent": latent, "final": final,
                "seconds": time.perf_counter() - start,
                "hook": hook.state_dict() if hook is not None and hasattr(hook, "state_dict") else None,
            })

    if resume is not None:
        final = resume["final"]
    else:
        final = record(0)
        save(0, final)
    bar = tqdm(range(done, cfg.iterations), desc=f"{task.name}:{algo}", disable=not progress,
               leave=False, initial=done, total=cfg.iterations)
    for it in bar:
        theta = search.ask()
        td = task.env.episode(theta)
        search.tell(td)
        if hook is not None:
            hook(algo, it + 1, search, td)
        final = record(it + 1)
        save(it + 1, final)
        bar.set_postfix(ret=f"{history['return_mean'][-1]:.3g}")
    bar.close()
    entry: dict[str, Any] = dict(history)
    entry["final"] = final
    entry["seconds"] = time.perf_counter() - start
    if latent:
        entry["latent_dim"] = latent
    if algo == "pepper-adaptive":
        entry["credit"] = task.credit  # its REPS credit is the task's, not in the config
    return entry


def _config_dict(cfg: RunConfig) -> dict:
    d = asdict(cfg)
    d["algos"] = list(d["algos"])
    return d


def run_task(
    task: Task,
    cfg: RunConfig,
    out: Path,
    *,
    progress: bool = True,
    logger=None,
    after_each: Callable[[dict], None] | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run every algorithm of ``cfg``; write ``out/results.json`` after each one.

    A checkpoint (``out/checkpoint.pt``: results so far, the running algorithm's search and
    RNG states) is written atomically after an iteration once ``cfg.checkpoint_every``
    seconds, and at least ten times the last checkpoint's own duration, have passed since the
    last one (``checkpoint_every=0``: after every iteration), and at the end of every
    algorithm. ``resume=True`` continues from it; the run then ends with the results of an
    uninterrupted run with the same seed (``seconds`` aside). If an algorithm raises,
    ``results.json`` keeps the finished algorithms and the running one's iterations so far
    under ``"partial": true``, with the error under ``"error"``, before the error propagates.
    """
    out = Path(out)
    run_config = _config_dict(cfg)
    state = load_checkpoint(out) if resume else None
    if state is not None and state["config"] != run_config:
        raise ValueError(
            f"the checkpoint in {out} was made with another configuration:\n{state['config']}\n"
            f"vs now\n{run_config}\nresume with the same options (or a new --out)"
        )
    config = dict(run_config)  # results.json's: the task's extras next to the shared settings
    config.update(config.pop("extra"))
    results: dict[str, Any] = state["results"] if state is not None else {
        "task": task.name, "config": config, "algorithms": {}
    }
    last, cost, latest = [time.monotonic()], [0.0], [None]

    def save(current: dict | None, force: bool = False) -> None:
        latest[0] = current
        # at most every checkpoint_every s, and spending at most ~10 % of the run on it
        # (30 CMA-ES states of 494 dims are ~180 MB a checkpoint)
        wait = cfg.checkpoint_every and max(cfg.checkpoint_every, 10 * cost[0])
        if not force and time.monotonic() - last[0] < wait:
            return
        t0 = time.monotonic()
        payload = {"config": run_config, "results": results, "current": current}
        atomic_save(lambda p: torch.save(payload, p), out / "checkpoint.pt")
        last[0] = time.monotonic()
        cost[0] = last[0] - t0

    for algo in cfg.algos:
        if algo in results["algorithms"]:
            continue  # finished before the interruption
        partial = state["current"] if state is not None and state["current"] and state["current"]["algo"] == algo else None
        try:
            results["algorithms"][algo] = run_algorithm(
                task, algo, cfg, progress=progress, logger=logger, resume=partial, checkpoint=save
            )
        except Exception as exc:  # keep what was learned: results.json says how far it got and why
            _save_broken_run(out, results, latest[0], exc)
            raise
        atomic_write_json(out / "results.json", results)
        save(None, force=True)
        if after_each is not None:
            after_each(results)
    return results


def _save_broken_run(out: Path, results: dict, current: dict | None, exc: Exception) -> None:
    """``results.json`` of a run that stopped on an error: the finished algorithms, the
    running one's iterations so far (``"partial": true``), and ``"error"``."""
    broken = dict(results, algorithms=dict(results["algorithms"]), error=f"{type(exc).__name__}: {exc}")
    if current is not None:
        broken["algorithms"][current["algo"]] = dict(
            current["history"], final=current["final"], partial=True, iterations_done=current["iteration"]
        )
    atomic_write_json(out / "results.json", broken)
