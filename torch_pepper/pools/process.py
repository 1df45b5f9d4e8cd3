"""Units of work side by side in worker processes: :class:`ProcessPool`.

A unit is any picklable callable ``unit(report) -> result``: it runs in a worker, calls
``report(news)`` as it goes (e.g. the iteration it reached), and returns a picklable
result. The pool knows nothing of what the units do; the runs of algorithms
(:mod:`torch_pepper.experiment.workers`) are one use of it.

Why not torch.multiprocessing's or torchrl's pools: those move tensors between processes
step by step; here a unit needs nothing but its own description and returns one small
result, so the standard library's ``multiprocessing.Pool`` (spawned, so no copy of the
parent's threads or BLAS state) is all it takes.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queues
from collections.abc import Callable, Hashable, Mapping
from typing import Any

__all__ = ["ProcessPool", "Unit", "set_worker_threads"]

#: a unit of work: called in a worker as ``unit(report)``, returns its result
Unit = Callable[[Callable[[Any], None]], Any]

_NEWS = None  # a worker's queue to the parent (the Pool's initializer sets it)


def set_worker_threads(threads: int) -> None:
    """A worker's numerics as the command line sets them: ``threads`` torch and BLAS threads,
    denormals flushed (far-off Gaussian features are float32 denormals: 8x slower matmuls)."""
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(threads)
    torch.set_flush_denormal(True)


def _start_worker(news, threads: int) -> None:
    global _NEWS
    _NEWS = news
    set_worker_threads(threads)


def _call(key: Hashable, unit: Unit, parent: int) -> Any:
    def report(news: Any) -> None:
        if os.getppid() != parent:  # the parent was killed: stop, its checkpoints are the resume's
            os._exit(1)
        _NEWS.put((key, news))

    return unit(report)


class ProcessPool:
    """Runs units in ``workers`` spawned processes with ``threads`` torch and BLAS threads
    each (:meth:`run`)."""

    def __init__(self, workers: int, *, threads: int = 1) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a whole number >= 1, got {workers!r}")
        self.workers, self.threads = workers, threads

    def run(
        self,
        units: Mapping[Hashable, Unit],
        *,
        done: Callable[[Hashable, Any], None],
        failed: Callable[[Hashable, Exception], None] = lambda key, exc: None,
        news: Callable[[Hashable, Any], None] = lambda key, news: None,
    ) -> None:
        """Run every unit (started in the mapping's order); ``done(key, result)`` is called in
        this process as each one ends, in the order they end, and ``news(key, value)`` for
        each ``report(value)`` of a unit.

        A unit's exception is raised here after ``failed(key, exception)`` and after the
        other workers are stopped (what they wrote stays on disk, e.g. for a resume).
        """
        if not units:
            return
        ctx = multiprocessing.get_context("spawn")
        queue = ctx.Queue()
        pool = ctx.Pool(min(self.workers, len(units)), initializer=_start_worker, initargs=(queue, self.threads))
        try:
            jobs = {key: pool.apply_async(_call, (key, unit, os.getpid())) for key, unit in units.items()}
            while jobs:
                try:
                    news(*queue.get(timeout=0.2))
                    continue
                except queues.Empty:
                    pass
                for key in [k for k, job in jobs.items() if job.ready()]:
                    try:
                        result = jobs.pop(key).get()  # re-raises a worker's exception
                    except Exception as exc:
                        failed(key, exc)
                        raise
                    done(key, result)
            pool.close()  # every job ended: the workers exit on their own
        except BaseException:
            pool.terminate()  # stop the other workers
            raise
        finally:
            pool.join()
            queue.close()
