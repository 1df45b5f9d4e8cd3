"""Runs algorithms on a task, trials batched, and writes ``results.json`` (DESIGN schema).

:func:`run_task` is the loop of a whole run (every algorithm, checkpoints, resume, a broken
run's record); :func:`run_algorithm` the ask/evaluate/tell loop of one algorithm.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .config import RunConfig
from .parallel import Throttle, part_path, remove_parts, run_task_in_workers
from .search import REGISTRY
from .search import Search, episode_returns, make_search
from .storage import (
    atomic_save,
    atomic_write_json,
    holds_finished_run,
    load_checkpoint,
    load_part,
    locked_folder,
    remove_temporaries,
    save_broken_run,
)

__all__ = ["IterationHook", "Task", "RunConfig", "evaluate_mean", "run_algorithm", "run_task"]


class IterationHook:
    """``Task.on_iteration``: called after every update as ``hook(algo, iteration, search, td)``
    (``td``: that iteration's rollouts ``[*B, H, T]``), e.g. to keep what the figures show.

    Its :meth:`state_dict` is checkpointed with the run, after every algorithm and within
    one, and :meth:`load_state_dict` restores it on every resume (also of a run whose
    algorithms all finished), so a task can always draw its figures from it once
    :func:`run_task` returns. A hook that keeps nothing needs only ``__call__``.
    """

    def __call__(self, algo: str, iteration: int, search: Search, td: TensorDictBase) -> None:
        pass

    def start(self, algo: str) -> None:
        """Called when an algorithm starts afresh (not on its resume), before its first
        episode: a hook that keeps per-algorithm state resets it here."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def merge(self, algo: str, state: dict, trials: tuple[int, int] | None = None) -> None:
        """Take in what a copy of this hook learnt of ``algo`` in a worker process
        (``run_task(workers=N)``), from the copy's :meth:`state_dict`: of all its trials, or
        (``trials=(lo, hi)``) of the trials ``lo..hi-1``, which the copy saw as learners
        ``0..hi-lo-1``. A hook that keeps state must override it to run in parallel
        (:func:`run_task` refuses one that does not); one that keeps nothing needs nothing."""


@dataclass
class Task:
    """What the runner needs of a task.

    Attributes:
        name: ``"arm"``, ``"bukin"``, ... (``results.json``'s ``"task"``).
        env: has ``episode(theta: (*B, H, d, p)) -> TensorDict [*B, H, T]``.
        action_dim, feature_dim: ``d``, ``p``.
        metrics: maps the mean policy's episode (``[*B, 1, T]``) and the search to per-trial
            metrics ``{name: (*B,)}`` (the return is always added).
        mean0: optional ``(trials, generator) -> (trials, d, p)`` initial means.
        temperature: ``lambda`` of the exponential reward transform, None if the rewards
            are already >= 0.
        on_iteration: optional :class:`IterationHook` (anything with its three methods).
        dtype: of the search's tensors.
        weighting: how the EM algorithms weigh rollouts, ``"topk"`` (the thesis) or ``"reps"``
            (signed returns), see :class:`~torch_pepper.search.SearchSettings`.
        space: where the EM algorithms fit their exploration, ``"action"`` (the thesis) or
            ``"parameter"`` (the rollouts' ``Theta``), see :class:`~torch_pepper.search.SearchSettings`.
        credit: how an algorithm whose registry entry declares ``credit`` (``pepper-adaptive``'s
            REPS) credits the steps of a rollout: ``"episode"``, or ``"features"`` (only for
            tasks where a step's reward depends on that step's action alone), see
            :class:`~torch_pepper.search.SearchSettings`.
    """

    name: str
    env: Any
    action_dim: int
    feature_dim: int
    metrics: Callable[[TensorDictBase, Any], dict[str, Tensor]] = lambda td, search: {}
    mean0: Callable[[int, torch.Generator], Tensor] | None = None
    temperature: float | None = None
    on_iteration: IterationHook | None = None
    dtype: torch.dtype = torch.float32
    weighting: str = "topk"
    space: str = "action"
    credit: str = "episode"

    def __post_init__(self) -> None:
        hook = self.on_iteration
        if hook is not None and not all(callable(getattr(hook, m, None)) for m in ("__call__", "state_dict", "load_state_dict")):
            raise TypeError(
                f"Task.on_iteration must be callable and have state_dict() and load_state_dict() "
                f"(subclass torch_pepper.runner.IterationHook), got {hook!r}"
            )


def _stats(x: Tensor) -> tuple[float, float]:
    x = x.double()
    std = x.std(correction=1) if x.numel() > 1 else torch.zeros(())
    return float(x.mean()), float(std)


def evaluate_mean(task: Task, search: Search) -> dict[str, Tensor]:
    """The mean policy's return (the mean over its episodes) and task metrics, per trial
    ``(*B,)``, played under torchrl's ``ExplorationType.DETERMINISTIC``."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        # one rollout per learner, [*B, 1, T], or N where the env plays N evaluation episodes
        td = task.env.episode(search.mean.unsqueeze(-3))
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
    (search state, RNG states, history); ``resume`` is such a state to continue from. The
    task's hook is the caller's to checkpoint (:func:`run_task` does). ``report(iteration)``
    is called after every iteration (a progress display in another process).

    ``trials=(start, stop)`` runs only those of ``cfg.trials`` trials, for an algorithm whose
    learners are independent (``Algorithm.batched=False``: learner ``b`` seeded ``s + b``);
    the entry then also holds ``"per_trial"`` (every metric's per-trial values at every
    iteration), from which :func:`~torch_pepper.parallel.merge_trials` rebuilds the entry of all trials.
    """
    from tqdm.auto import tqdm

    if cfg.latent_dim is None or cfg.init_variance is None:
        raise ValueError("RunConfig.latent_dim and init_variance must be set before a run (None is a task's "
                         "placeholder for a value it derives from the env)")
    lo, hi = (0, cfg.trials) if trials is None else trials
    if trials is not None and (REGISTRY[algo].batched or not 0 <= lo < hi <= cfg.trials):
        raise ValueError(f"trials={trials}: only an algorithm with independent learners (batched=False) runs a "
                         f"range of trials, within 0..{cfg.trials}")
    g = torch.Generator().manual_seed(cfg.seed)
    mean0 = None if task.mean0 is None else task.mean0(cfg.trials, g)[lo:hi].to(cfg.device, task.dtype)
    search = make_search(
        algo,
        action_dim=task.action_dim,
        feature_dim=task.feature_dim,
        batch_shape=(hi - lo,),
        rollouts=cfg.rollouts,
        elites=cfg.elites,
        init_variance=cfg.init_variance,
        latent_dim=cfg.latent_dim,
        temperature=task.temperature,
        variance_floor=cfg.variance_floor,
        estep=cfg.estep,
        weighting=task.weighting,
        space=task.space,
        credit=task.credit,
        mean0=mean0,
        seed=cfg.seed + lo,
        dtype=task.dtype,
        device=cfg.device,
    )
    hook = task.on_iteration
    history: dict[str, list[float]] = {}
    latent: list[float] = []
    per_trial: dict[str, list[list[float]]] = {}  # with trials=(lo, hi) only
    done, spent = 0, 0.0
    if resume is not None:
        search.load_state_dict(resume["search"])
        _set_rng_state(resume["rng"])
        history, latent, per_trial = resume["history"], resume["latent"], resume.get("per_trial", {})
        done, spent = resume["iteration"], resume["seconds"]
    start = time.perf_counter() - spent

    def record(it: int) -> dict[str, Tensor]:
        m = evaluate_mean(task, search)
        for k, v in m.items():
            mu, sd = _stats(v)
            history.setdefault(f"{k}_mean", []).append(mu)
            history.setdefault(f"{k}_std", []).append(sd)
            if logger is not None:
                logger.log_scalar(f"{algo}/{k}_mean", mu, step=it)
        dims = search.latent_dims
        if dims is not None:
            latent.append(float(dims.double().mean()))  # mean over trials
        values = {k: v.double().cpu().tolist() for k, v in m.items()}
        if trials is not None:
            for k, v in values.items():
                per_trial.setdefault(k, []).append(v)
        return values

    def save(it: int, final: dict) -> None:
        if checkpoint is not None:
            checkpoint({
                "algo": algo, "iteration": it, "search": search.state_dict(), "rng": _rng_state(),
                "history": history, "latent": latent, "per_trial": per_trial, "final": final,
                "seconds": time.perf_counter() - start,
            })

    if resume is not None:
        final = resume["final"]
    else:
        on_start = getattr(hook, "start", None)  # optional: IterationHook has it
        if on_start is not None:
            on_start(algo)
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
        if report is not None:
            report(it + 1)
    bar.close()
    entry: dict[str, Any] = dict(history)
    entry["final"] = final
    entry["seconds"] = time.perf_counter() - start
    if latent:
        entry["latent_dim"] = latent
    if REGISTRY[algo].credit:
        entry["credit"] = REGISTRY[algo].credit_for(task.credit)  # from the task, not in the config
    if trials is not None:
        entry["per_trial"] = per_trial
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
    workers: int = 1,
    make_task: Callable[[], Task] | None = None,
) -> dict[str, Any]:
    """Run every algorithm of ``cfg``; write ``out/results.json`` after each one and at the end.

    A checkpoint (``out/checkpoint.pt``: the task's name, the configuration, the results so
    far, the running algorithm's search and RNG states, and the task hook's state) is written
    atomically after an iteration once ``cfg.checkpoint_every`` seconds, and at least ten
    times the last checkpoint's own duration, have passed since the last one
    (``checkpoint_every=0``: after every iteration), and at the end of every algorithm.

    ``resume=True`` continues from it, after refusing another task's checkpoint or another
    configuration and removing the temporary files an interrupted write left; it restores
    the hook's state, and ends with the results of an uninterrupted run with the same seed
    (``seconds`` aside), rewriting ``results.json`` even if every algorithm had finished.

    If an algorithm raises, ``results.json`` keeps the finished algorithms and the running
    one's iterations so far under ``"partial": true``, with the error under ``"error"``,
    before the error propagates -- unless ``results.json`` holds the record of an earlier,
    finished run that this run has not replaced yet: that record is kept.

    ``workers > 1`` runs the algorithms side by side in that many spawned processes
    (:mod:`torch_pepper.parallel`), with results equal to one process's: ``make_task`` (a
    picklable callable returning this task) builds the task in each worker, a worker
    checkpoints its algorithm to ``out/checkpoint.ALGO.pt`` (a resume with any number of
    workers continues from it), and the task's hook must have
    :meth:`IterationHook.merge`. The logger gets each algorithm's curves when it ends.

    While it runs, ``out`` holds ``run.lock`` (:func:`~torch_pepper.storage.locked_folder`): a
    second run into ``out`` meanwhile raises :class:`~torch_pepper.storage.FolderInUseError`.
    """
    cfg.check()
    hook = task.on_iteration
    if workers > 1 and make_task is None:
        raise ValueError("run_task(workers > 1) needs make_task, a picklable callable that builds the task in "
                         "each worker process (e.g. functools.partial of a module-level function)")
    if workers > 1 and hook is not None and type(hook).merge is IterationHook.merge \
            and type(hook).state_dict is not IterationHook.state_dict:
        raise ValueError(f"the task's hook {type(hook).__name__} keeps state but has no merge(), so its "
                         "algorithms cannot run in worker processes: run with workers=1")
    out = Path(out)
    run_config = _config_dict(cfg)
    state = load_checkpoint(out) if resume else None
    with locked_folder(out):  # a second run into out is refused until this one ends
        if state is not None:
            if state.get("task") != task.name:
                raise ValueError(
                    f"the checkpoint in {out} is of the {state.get('task')!r} task, not {task.name!r}: "
                    f"resume it as its own task (nothing was written)"
                )
            if state["config"] != run_config:
                raise ValueError(
                    f"the checkpoint in {out} was made with another configuration:\n{state['config']}\n"
                    f"vs now\n{run_config}\nresume with the same settings, or start a new run in another folder"
                )
            remove_temporaries(out)
            if hook is not None and state.get("hook") is not None:
                hook.load_state_dict(state["hook"])
        config = dict(run_config)  # results.json's: the task's extras next to the shared settings
        config.update(config.pop("extra"))
        results: dict[str, Any] = state["results"] if state is not None else {
            "task": task.name, "config": config, "algorithms": {}
        }
        # a new run keeps an earlier finished run's record until it has results of its own
        keep_earlier = [not resume and holds_finished_run(out / "results.json")]
        latest: list[dict | None] = [None]

        def write_results() -> None:
            results["algorithms"] = {a: results["algorithms"][a] for a in cfg.algos if a in results["algorithms"]}
            atomic_write_json(out / "results.json", results)
            keep_earlier[0] = False

        # the units of a run in worker processes: their trial ranges, and the finished ranges'
        # entries until all of an algorithm's are in (checkpointed, so a resume keeps them)
        store = {"plan": {}, "parts": {}} if state is None else {"plan": state.get("plan", {}),
                                                                "parts": state.get("parts", {})}

        def write(current: dict | None) -> None:
            payload = {"task": task.name, "config": run_config, "results": results, "current": current,
                       "hook": None if hook is None else hook.state_dict(), **store}
            atomic_save(lambda p: torch.save(payload, p), out / "checkpoint.pt")

        # (30 CMA-ES states of 494 dims are ~180 MB a checkpoint)
        throttle = Throttle(cfg.checkpoint_every, write)

        def save(current: dict | None, force: bool = False) -> None:
            latest[0] = current
            throttle(current, force)

        def partial(algo: str, trials: tuple[int, int] | None = None) -> dict | None:
            """Where ``algo`` (its ``trials``) stopped: the checkpoint's running algorithm, or a worker's part."""
            current = state["current"] if state is not None else None
            if trials is None and current and current["algo"] == algo:
                return current
            return load_part(part_path(out, algo, trials)) if resume else None

        def finished(algo: str, entry: dict) -> None:
            results["algorithms"][algo] = entry
            store["plan"].pop(algo, None)
            store["parts"].pop(algo, None)
            write_results()
            save(None, force=True)
            remove_parts(out, algo)
            if after_each is not None:
                after_each(results)

        def broken(algo: str, current: dict | None, exc: Exception) -> None:
            if not keep_earlier[0]:  # keep what was learned: results.json says how far it got and why
                save_broken_run(out, results, current, exc)

        pending = [a for a in cfg.algos if a not in results["algorithms"]]  # others finished before
        if not resume:  # a new run in an old run's folder must not continue that run's parts
            for algo in pending:
                remove_parts(out, algo)
        if workers > 1 and len(pending) > 1:
            run_task_in_workers(task, cfg, out, pending, workers, make_task, store, partial, finished, broken, save,
                                logger, progress)
        for algo in pending if workers <= 1 or len(pending) <= 1 else ():
            try:  # (a worker run's finished trial ranges are not needed: one process runs all trials)
                entry = run_algorithm(task, algo, cfg, progress=progress, logger=logger, resume=partial(algo),
                                      checkpoint=save)
            except Exception as exc:
                broken(algo, latest[0], exc)
                raise
            finished(algo, entry)
        write_results()  # also on the resume of a finished run: rebuilds a lost or damaged file
        return results
