"""Algorithms of one run side by side in worker processes (``run_task(workers=N)``).

A unit of work is an algorithm, or a range of its trials for one whose learners are
independent (``Algorithm.batched=False``, e.g. pycma's strategies, one per learner, each on
its own random stream): it runs in a worker exactly as it would in the main process, so
the results equal a run with one process. Each worker checkpoints its unit to
``out/checkpoint.<algo>.pt`` (``checkpoint.<algo>.<lo>-<hi>.pt`` for trials ``lo..hi-1``),
which a resume continues; the main process gathers the finished entries, the task hook's
state (:meth:`~torch_pepper.runner.IterationHook.merge`) and the progress.

Why not torch.multiprocessing's or torchrl's pools: those move tensors between processes
step by step; here a worker needs nothing but its algorithm's name and returns one
results entry, so the standard library's ``multiprocessing.Pool`` (spawned, so no copy of
the parent's threads or BLAS state) is all it takes.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queues
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["Throttle", "merge_trials", "part_path", "remove_parts", "run_in_processes", "run_task_in_workers",
           "split_trials"]

#: a unit of work: an algorithm and the range ``(lo, hi)`` of its trials it runs, or None for all
Unit = tuple[str, "tuple[int, int] | None"]


def part_path(out: Path, algo: str, trials: tuple[int, int] | None = None) -> Path:
    """Where a worker checkpoints ``algo`` (its ``trials`` range) while it runs."""
    tail = "" if trials is None else f".{trials[0]}-{trials[1]}"
    return Path(out) / f"checkpoint.{algo}{tail}.pt"


def remove_parts(out: Path, algo: str) -> None:
    """Remove every worker checkpoint of ``algo`` in ``out``."""
    for path in [part_path(out, algo), *Path(out).glob(f"checkpoint.{algo}.*-*.pt")]:
        path.unlink(missing_ok=True)


def split_trials(trials: int, parts: int) -> list[tuple[int, int]]:
    """``trials`` into ``parts`` consecutive ranges as equal as can be (none empty)."""
    parts = max(1, min(parts, trials))
    bounds = [round(i * trials / parts) for i in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


class Throttle:
    """Saves at most every ``every`` seconds, and spends at most ~10 % of the time saving
    (``every=0``: always); ``force`` saves regardless."""

    def __init__(self, every: float, write: Callable[[Any], None]) -> None:
        self.every, self.write = every, write
        self.last, self.cost = time.monotonic(), 0.0

    def __call__(self, payload: Any, force: bool = False) -> None:
        wait = self.every and max(self.every, 10 * self.cost)
        if not force and time.monotonic() - self.last < wait:
            return
        t0 = time.monotonic()
        self.write(payload)
        self.last = time.monotonic()
        self.cost = self.last - t0


_NEWS = None  # a worker's queue to the parent's progress display (Pool's initializer sets it)


def _start_worker(news, threads: int) -> None:
    global _NEWS
    import torch
    from threadpoolctl import threadpool_limits

    _NEWS = news
    torch.set_num_threads(threads)
    threadpool_limits(threads)
    torch.set_flush_denormal(True)  # as the command line does: far-off features are denormals


def _work(make_task, unit: Unit, cfg, out: str, resume: dict | None, parent: int) -> tuple:
    """One unit in a worker: its results entry and its task hook's state."""
    import torch

    from .runner import run_algorithm
    from .storage import atomic_save

    algo, trials = unit
    task = make_task()
    hook = task.on_iteration
    if resume is not None and hook is not None and resume.get("hook") is not None:
        hook.load_state_dict(resume["hook"])
    path = part_path(Path(out), algo, trials)

    def write(current: dict) -> None:
        payload = dict(current, hook=None if hook is None else hook.state_dict())
        atomic_save(lambda p: torch.save(payload, p), path)

    def report(iteration: int) -> None:
        if os.getppid() != parent:  # the parent was killed: stop, its checkpoint is the resume's
            os._exit(1)
        _NEWS.put((unit, iteration))

    save = Throttle(cfg.checkpoint_every, write)
    entry = run_algorithm(task, algo, cfg, progress=False, resume=resume, checkpoint=save, report=report, trials=trials)
    return entry, None if hook is None else hook.state_dict()


def run_in_processes(
    make_task: Callable[[], Any],
    units: Sequence[Unit],
    cfg,
    out: Path,
    *,
    workers: int,
    resume: Callable[[Unit], dict | None],
    finished: Callable[[Unit, dict, dict | None], None],
    failed: Callable[[Unit, Exception], None] = lambda unit, exc: None,
    first: Callable[[Unit], bool] = lambda unit: False,
    threads: int = 1,
    progress: bool = True,
    desc: str = "",
) -> None:
    """Run the ``units`` (algorithm, trial range or None) in ``workers`` spawned processes;
    ``finished(unit, entry, hook_state)`` is called in this process as each one ends (in
    the order they end).

    Args:
        make_task: a picklable callable returning the :class:`~torch_pepper.runner.Task`
            (each worker builds its own).
        resume: ``unit -> `` the state to continue it from, or None.
        failed: ``(unit, exception)``, called before a worker's exception is raised here.
        first: units it holds true for are started first (the slow ones, so that the
            others fill the remaining workers; the order changes no result).
        threads: torch and BLAS threads per worker.

    A worker's exception is raised here after the other workers are stopped; their
    algorithms' checkpoints stay in ``out`` for a resume.
    """
    from tqdm.auto import tqdm

    order = sorted(units, key=lambda u: not first(u))
    ctx = multiprocessing.get_context("spawn")
    news = ctx.Queue()
    states = {a: resume(a) for a in order}
    done = {a: (s or {}).get("iteration", 0) for a, s in states.items()}
    bar = tqdm(total=len(order) * cfg.iterations, initial=sum(done.values()), desc=desc, disable=not progress)
    pool = ctx.Pool(min(workers, len(order)), initializer=_start_worker, initargs=(news, threads))
    try:
        jobs = {u: pool.apply_async(_work, (make_task, u, cfg, str(out), states[u], os.getpid())) for u in order}
        while jobs:
            try:
                unit, it = news.get(timeout=0.2)
                bar.update(it - done[unit])
                done[unit] = it
                continue
            except queues.Empty:
                pass
            for unit in [u for u, job in jobs.items() if job.ready()]:
                try:
                    entry, hook_state = jobs.pop(unit).get()  # re-raises a worker's exception
                except Exception as exc:
                    failed(unit, exc)
                    raise
                finished(unit, entry, hook_state)
                bar.set_postfix_str(f"{unit[0]} done")
        pool.close()  # every job ended: the workers exit on their own
    except BaseException:
        pool.terminate()  # stop the other workers (their checkpoints stay for a resume)
        raise
    finally:
        pool.join()
        news.close()
        bar.close()


def merge_trials(parts: Sequence[dict]) -> dict[str, Any]:
    """The results entry of all trials from the entries of consecutive trial ranges
    (``run_algorithm(trials=...)``, in trial order): the same numbers as one run of all of
    them. ``seconds`` is wall time, the slowest range's: the ranges run side by side."""
    import torch

    from .runner import _stats

    entry: dict[str, Any] = {}
    for k in parts[0]["per_trial"]:
        iterations = len(parts[0]["per_trial"][k])
        stats = [_stats(torch.tensor([x for part in parts for x in part["per_trial"][k][it]], dtype=torch.float64))
                 for it in range(iterations)]
        entry[f"{k}_mean"] = [mu for mu, _ in stats]
        entry[f"{k}_std"] = [sd for _, sd in stats]
    entry["final"] = {k: [x for part in parts for x in part["final"][k]] for k in parts[0]["final"]}
    entry["seconds"] = max(part["seconds"] for part in parts)
    if "latent_dim" in parts[0]:  # a mean over trials: weighted by each range's trials
        sizes = [len(part["final"]["return"]) for part in parts]
        entry["latent_dim"] = [sum(n * part["latent_dim"][it] for n, part in zip(sizes, parts)) / sum(sizes)
                               for it in range(len(parts[0]["latent_dim"]))]
    if "credit" in parts[0]:
        entry["credit"] = parts[0]["credit"]
    return entry


def run_task_in_workers(task, cfg, out, algos, workers, make_task, store, partial, finished, broken, save, logger,
                        progress) -> None:
    """:func:`~torch_pepper.runner.run_task`'s algorithms in worker processes (:func:`run_in_processes`).

    An algorithm whose learners are independent (``Algorithm.batched=False``) is split into
    ``workers`` ranges of trials, unless a one-process run left it part-way (it then goes on
    whole); the split is kept in the checkpoint, so a resume continues the same ranges.
    """
    import torch

    from .search import REGISTRY
    from .storage import load_part

    hook = task.on_iteration
    plan, parts = store["plan"], store["parts"]
    for algo in algos:
        if algo not in plan:
            split = not REGISTRY[algo].batched and cfg.trials > 1 and partial(algo) is None
            plan[algo] = split_trials(cfg.trials, workers) if split else [None]
    units = [(a, t) for a in algos for t in plan[a] if t is None or f"{t[0]}-{t[1]}" not in parts.get(a, {})]
    save(None, force=True)  # a resumable checkpoint from the start: the workers checkpoint their parts

    def done(unit, entry: dict, hook_state: dict | None) -> None:
        algo, trials = unit
        if hook is not None and hook_state is not None:
            hook.merge(algo, hook_state, trials)
        if trials is not None:
            parts.setdefault(algo, {})[f"{trials[0]}-{trials[1]}"] = entry
            save(None, force=True)
            part_path(out, algo, trials).unlink(missing_ok=True)
            if len(parts[algo]) < len(plan[algo]):
                return
            entry = merge_trials([parts[algo][f"{lo}-{hi}"] for lo, hi in plan[algo]])
        if logger is not None:
            for key, values in entry.items():
                if key.endswith("_mean") and isinstance(values, list):
                    for it, value in enumerate(values):
                        logger.log_scalar(f"{algo}/{key}", value, step=it)
        finished(algo, entry)

    def failed(unit, exc: Exception) -> None:
        broken(unit[0], load_part(part_path(out, *unit)), exc)  # an unreadable part: none, with a warning

    run_in_processes(make_task, units, cfg, out, workers=workers, resume=lambda u: partial(*u), finished=done,
                     failed=failed, first=lambda u: not REGISTRY[u[0]].batched, threads=torch.get_num_threads(),
                     progress=progress, desc=task.name)
