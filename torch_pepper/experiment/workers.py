"""A run's algorithms side by side in worker processes (``run_task(workers=N)``).

A unit of work (:class:`AlgorithmUnit`) is an algorithm, or a range of its trials for one
whose learners are independent (``Algorithm.batched=False``, e.g. pycma's strategies, one
per learner, each on its own random stream): it runs in a worker exactly as it would in the
main process, so the results equal a run with one process. Each worker checkpoints its unit
to ``out/checkpoint.<algo>.pt`` (``checkpoint.<algo>.<lo>-<hi>.pt`` for trials
``lo..hi-1``), which a resume continues; the main process gathers the finished entries, the
task hook's state (:meth:`~torch_pepper.experiment.IterationHook.merge`) and the progress.
The processes are a :class:`~torch_pepper.pools.process.ProcessPool`, which knows nothing
of algorithms.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from .config import RunConfig
from .results import log_entry, merge_trials
from .storage import Throttle, atomic_save, load_part, part_path
from .task import Task

__all__ = ["AlgorithmUnit", "RunRecord", "run_in_workers", "split_trials"]


class Pool(Protocol):
    """Where units run: :class:`~torch_pepper.pools.process.ProcessPool` (local processes)
    or :class:`~torch_pepper.pools.ray.RayPool` (a Ray cluster)."""

    workers: int

    def run(self, units: dict, *, done: Callable, failed: Callable, news: Callable) -> None: ...


class RunRecord(Protocol):
    """What :func:`run_in_workers` needs of the run it works for (a
    :class:`~torch_pepper.experiment.Run`): its settings, the split of its algorithms into
    units (``plan``: algorithm -> trial ranges; ``parts``: algorithm -> the finished ranges'
    entries), where each unit stopped, and what to do when one ends or fails."""

    task: Task
    cfg: RunConfig
    out: Path
    logger: Any
    plan: dict
    parts: dict

    def partial(self, algo: str, trials: tuple[int, int] | None = None) -> dict | None: ...

    def save(self, current: dict | None, force: bool = False) -> None: ...

    def finished(self, algo: str, entry: dict) -> None: ...

    def broken(self, algo: str, current: dict | None, exc: Exception) -> None: ...


def split_trials(trials: int, parts: int) -> list[tuple[int, int]]:
    """``trials`` into ``parts`` consecutive ranges as equal as can be (none empty).

    >>> split_trials(5, 2)
    [(0, 2), (2, 5)]
    """
    parts = max(1, min(parts, trials))
    bounds = [round(i * trials / parts) for i in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


@dataclass
class AlgorithmUnit:
    """One algorithm (its ``trials`` range, or all) of a run, to be called in a worker: it
    builds the task with ``make_task`` (picklable), continues from ``resume`` (a part
    checkpoint) if given, checkpoints itself to its part file in ``out``, and returns its
    results entry and its copy of the task hook's state. Called again after its worker died,
    it goes on from its own part checkpoint instead, where that is readable."""

    make_task: Callable[[], Task]
    algo: str
    trials: tuple[int, int] | None
    cfg: RunConfig
    out: str
    resume: dict | None = None

    def __call__(self, report: Callable[[int], None]) -> tuple[dict, dict | None]:
        import torch

        from .loop import run_algorithm

        path = part_path(Path(self.out), self.algo, self.trials)
        # a unit run again (its worker died) goes on from its own part, where this node sees it
        resume = load_part(path) if path.is_file() else self.resume
        task = self.make_task()
        hook = task.on_iteration
        if resume is not None and hook is not None and resume.get("hook") is not None:
            hook.load_state_dict(resume["hook"])

        def write(current: dict) -> None:
            payload = dict(current, hook=None if hook is None else hook.state_dict())
            atomic_save(lambda p: torch.save(payload, p), path)

        entry = run_algorithm(task, self.algo, self.cfg, progress=False, resume=resume,
                              checkpoint=Throttle(self.cfg.checkpoint_every, write), report=report, trials=self.trials)
        return entry, None if hook is None else hook.state_dict()


def run_in_workers(run: RunRecord, algos: list[str], make_task: Callable[[], Task], pool: Pool, *,
                   progress: bool = True) -> None:
    """The ``algos`` of ``run`` as units in ``pool``, each finished algorithm handed to
    ``run.finished`` as it ends.

    An algorithm whose learners are independent (``Algorithm.batched=False``) is split into
    ``pool.workers`` ranges of trials, unless a one-process run left it part-way (it then
    goes on whole); the split is kept in the run's checkpoint, so a resume continues the
    same ranges. The slow split ones start first (the order changes no result).
    """
    from tqdm.auto import tqdm

    from ..search import REGISTRY

    cfg, out, hook = run.cfg, run.out, run.task.on_iteration
    plan, parts = run.plan, run.parts
    for algo in algos:
        if algo not in plan:
            split = not REGISTRY[algo].batched and cfg.trials > 1 and run.partial(algo) is None
            plan[algo] = split_trials(cfg.trials, pool.workers) if split else [None]
    keys = [(a, t) for a in algos for t in plan[a] if t is None or f"{t[0]}-{t[1]}" not in parts.get(a, {})]
    keys.sort(key=lambda key: REGISTRY[key[0]].batched)
    units = {key: AlgorithmUnit(make_task, *key, cfg, str(out), run.partial(*key)) for key in keys}
    run.save(None, force=True)  # a resumable checkpoint from the start: the workers checkpoint their parts
    reached = {key: (unit.resume or {}).get("iteration", 0) for key, unit in units.items()}
    bar = tqdm(total=len(units) * cfg.iterations, initial=sum(reached.values()), desc=run.task.name,
               disable=not progress)

    def news(key, iteration: int) -> None:
        bar.update(iteration - reached[key])
        reached[key] = iteration

    def done(key, result: tuple[dict, dict | None]) -> None:
        (algo, trials), (entry, hook_state) = key, result
        bar.set_postfix_str(f"{algo} done")
        if hook is not None and hook_state is not None:
            hook.merge(algo, hook_state, trials)
        if trials is not None:
            parts.setdefault(algo, {})[f"{trials[0]}-{trials[1]}"] = entry
            run.save(None, force=True)
            part_path(out, algo, trials).unlink(missing_ok=True)
            if len(parts[algo]) < len(plan[algo]):
                return
            entry = merge_trials([parts[algo][f"{lo}-{hi}"] for lo, hi in plan[algo]])
        if run.logger is not None:
            log_entry(run.logger, algo, entry)
        run.finished(algo, entry)

    def failed(key, exc: Exception) -> None:
        run.broken(key[0], load_part(part_path(out, *key)), exc)  # an unreadable part: none, with a warning

    try:
        pool.run(units, done=done, failed=failed, news=news)
    finally:
        bar.close()
