"""A whole run: every algorithm of a configuration on a task, into a folder that holds its
``results.json``, its checkpoint and its lock (:class:`Run`, :func:`run_task`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ..cluster import check_cluster
from .config import RunConfig
from .loop import run_algorithm
from ..pools.process import ProcessPool
from ..pools.ray import RayPool
from .results import config_dict
from .storage import (
    Throttle,
    atomic_save,
    atomic_write_json,
    holds_finished_run,
    load_checkpoint,
    load_part,
    locked_folder,
    part_path,
    remove_parts,
    remove_temporaries,
    save_broken_run,
)
from .task import IterationHook, Task
from .workers import run_in_workers

__all__ = ["Run", "run_task"]


class Run:
    """The results, the checkpoint and the task hook of one run into ``out``, continued from
    a checkpoint's ``state`` if given (after refusing another task's or another
    configuration's, and removing the temporary files an interrupted write left).

    Attributes:
        results: the ``results.json`` dict so far.
        plan, parts: of algorithms run in worker processes: their trial ranges, and the
            finished ranges' entries until all of an algorithm's are in (checkpointed, so a
            resume keeps them).
    """

    def __init__(self, task: Task, cfg: RunConfig, out: Path, state: dict | None = None, *, logger=None,
                 after_each: Callable[[dict], None] | None = None) -> None:
        self.task, self.cfg, self.out, self.state = task, cfg, Path(out), state
        self.logger, self.after_each = logger, after_each
        self.hook = task.on_iteration
        self.config = config_dict(cfg)
        if state is not None:
            self._take_over(state)
        recorded = dict(self.config)  # results.json's: the task's extras next to the shared settings
        recorded.update(recorded.pop("extra"))
        self.results: dict[str, Any] = state["results"] if state is not None else {
            "task": task.name, "config": recorded, "algorithms": {}}
        # a new run keeps an earlier finished run's record until it has results of its own
        self.keep_earlier = state is None and holds_finished_run(self.out / "results.json")
        self.plan: dict = {} if state is None else state.get("plan", {})
        self.parts: dict = {} if state is None else state.get("parts", {})
        self.current: dict | None = None  # the running algorithm's last state, for a broken run's record
        # (30 CMA-ES states of 494 dims are ~180 MB a checkpoint)
        self.throttle = Throttle(cfg.checkpoint_every, self._write_checkpoint)

    def _take_over(self, state: dict) -> None:
        out, name = self.out, self.task.name
        if state.get("task") != name:
            raise ValueError(f"the checkpoint in {out} is of the {state.get('task')!r} task, not {name!r}: "
                             f"resume it as its own task (nothing was written)")
        if state["config"] != self.config:
            raise ValueError(f"the checkpoint in {out} was made with another configuration:\n{state['config']}\n"
                             f"vs now\n{self.config}\nresume with the same settings, or start a new run in another "
                             "folder")
        remove_temporaries(out)
        if self.hook is not None and state.get("hook") is not None:
            self.hook.load_state_dict(state["hook"])

    def pending(self) -> list[str]:
        """The configuration's algorithms that have no entry yet."""
        return [a for a in self.cfg.algos if a not in self.results["algorithms"]]

    def partial(self, algo: str, trials: tuple[int, int] | None = None) -> dict | None:
        """Where ``algo`` (its ``trials``) stopped: the checkpoint's running algorithm, or a
        worker's part; None for a new run."""
        if self.state is None:
            return None
        current = self.state["current"]
        if trials is None and current and current["algo"] == algo:
            return current
        return load_part(part_path(self.out, algo, trials))

    def write_results(self) -> None:
        results = self.results
        results["algorithms"] = {a: results["algorithms"][a] for a in self.cfg.algos if a in results["algorithms"]}
        atomic_write_json(self.out / "results.json", results)
        self.keep_earlier = False

    def _write_checkpoint(self, current: dict | None) -> None:
        payload = {"task": self.task.name, "config": self.config, "results": self.results, "current": current,
                   "hook": None if self.hook is None else self.hook.state_dict(), "plan": self.plan,
                   "parts": self.parts}
        atomic_save(lambda p: torch.save(payload, p), self.out / "checkpoint.pt")

    def save(self, current: dict | None, force: bool = False) -> None:
        """Checkpoint the run with the running algorithm's ``current`` state (throttled unless
        ``force``)."""
        self.current = current
        self.throttle(current, force)

    def finished(self, algo: str, entry: dict) -> None:
        self.results["algorithms"][algo] = entry
        self.plan.pop(algo, None)
        self.parts.pop(algo, None)
        self.write_results()
        self.save(None, force=True)
        remove_parts(self.out, algo)
        if self.after_each is not None:
            self.after_each(self.results)

    def broken(self, algo: str, current: dict | None, exc: Exception) -> None:
        """Record an algorithm that raised: ``results.json`` says how far it got and why --
        unless it holds an earlier finished run that this run has not replaced yet."""
        if not self.keep_earlier:
            save_broken_run(self.out, self.results, current, exc)

    def run_here(self, algo: str, progress: bool = True) -> None:
        """``algo``, all its trials, in this process."""
        try:
            entry = run_algorithm(self.task, algo, self.cfg, progress=progress, logger=self.logger,
                                  resume=self.partial(algo), checkpoint=self.save)
        except Exception as exc:
            self.broken(algo, self.current, exc)
            raise
        self.finished(algo, entry)


def _check_workers(task: Task, workers: int, make_task) -> None:
    hook = task.on_iteration
    if workers > 1 and make_task is None:
        raise ValueError("run_task(workers > 1 or cluster=...) needs make_task, a picklable callable that builds the task in "
                         "each worker process (e.g. functools.partial of a module-level function)")
    if workers > 1 and hook is not None and type(hook).merge is IterationHook.merge \
            and type(hook).state_dict is not IterationHook.state_dict:
        raise ValueError(f"the task's hook {type(hook).__name__} keeps state but has no merge(), so its "
                         "algorithms cannot run in worker processes: run with workers=1")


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
    cluster: str | None = None,
) -> dict[str, Any]:
    """Run every algorithm of ``cfg``; write ``out/results.json`` after each one and at the end.

    A checkpoint (``out/checkpoint.pt``: the task's name, the configuration, the results so
    far, the running algorithm's search and RNG states, and the task hook's state) is written
    atomically after an iteration once ``cfg.checkpoint_every`` seconds, and at least ten
    times the last checkpoint's own duration, have passed since the last one
    (``checkpoint_every=0``: after every iteration), and at the end of every algorithm.

    ``resume=True`` continues from it (see :class:`Run`): it restores the hook's state, and
    ends with the results of an uninterrupted run with the same seed (``seconds`` aside),
    rewriting ``results.json`` even if every algorithm had finished.

    If an algorithm raises, ``results.json`` keeps the finished algorithms and the running
    one's iterations so far under ``"partial": true``, with the error under ``"error"``,
    before the error propagates -- unless ``results.json`` holds the record of an earlier,
    finished run that this run has not replaced yet: that record is kept.

    ``workers > 1`` runs the algorithms side by side in that many spawned processes
    (:mod:`torch_pepper.experiment.workers`), with results equal to one process's:
    ``make_task`` (a picklable callable returning this task) builds the task in each worker,
    a worker checkpoints its algorithm to ``out/checkpoint.ALGO.pt`` (a resume with any
    number of workers continues from it), and the task's hook must have
    :meth:`IterationHook.merge`. The logger gets each algorithm's curves when it ends.

    ``cluster`` (``"ray"``, ``"auto"``, ``"ray://HOST:PORT"``) runs the same units as Ray
    tasks on that cluster (:class:`~torch_pepper.pools.ray.RayPool`), split for
    its CPUs, with the same results as the local pool for the same split; it needs
    ``make_task`` as ``workers > 1`` does.

    While it runs, ``out`` holds ``run.lock`` (:func:`~torch_pepper.experiment.storage.locked_folder`):
    a second run into ``out`` meanwhile raises :class:`~torch_pepper.experiment.storage.FolderInUseError`.
    """
    cfg.check()
    if cluster is not None:
        check_cluster(cluster)
    _check_workers(task, 2 if cluster is not None else workers, make_task)
    out = Path(out)
    state = load_checkpoint(out) if resume else None
    with locked_folder(out):  # a second run into out is refused until this one ends
        run = Run(task, cfg, out, state, logger=logger, after_each=after_each)
        pending = run.pending()  # the others finished before
        if not resume:  # a new run in an old run's folder must not continue that run's parts
            for algo in pending:
                remove_parts(out, algo)
        if cluster is not None and pending:
            run_in_workers(run, pending, make_task, RayPool(cluster, threads=torch.get_num_threads()),
                           progress=progress)
        elif workers > 1 and len(pending) > 1:
            run_in_workers(run, pending, make_task, ProcessPool(workers, threads=torch.get_num_threads()),
                           progress=progress)
        else:  # (a worker run's finished trial ranges are not needed: one process runs all trials)
            for algo in pending:
                run.run_here(algo, progress)
        run.write_results()  # also on the resume of a finished run: rebuilds a lost or damaged file
        return run.results
