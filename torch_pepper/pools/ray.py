"""Units of work on a Ray cluster: :class:`RayPool`, the cluster implementation of
:class:`~torch_pepper.pools.process.ProcessPool`'s :meth:`run`.

A unit (a picklable ``unit(report) -> result``) runs as a Ray task with ``threads`` CPUs;
``report(news)`` reaches the driver through a Ray queue. Ray reruns a task whose worker
process or node died (``retries`` times); the unit then starts again from what it saved
(an :class:`~torch_pepper.experiment.workers.AlgorithmUnit` from its part checkpoint,
where the node can read it, else from its start), so the results are unchanged, and the
driver warns once per rerun, naming the unit.

Why Ray tasks rather than torchrl's ``RayCollector``: a unit is a whole algorithm (or a
range of its trials) that returns one results entry, not a stream of frames from a policy
the driver updates; ``RayCollector`` moves batches of steps to the driver at every call.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Hashable, Mapping
from typing import Any

from ..cluster import connect

__all__ = ["RayPool"]

_STARTED = "__started__"  # the news a unit sends first, with its process id


def _call(key: Hashable, unit, queue, threads: int) -> Any:
    from .process import set_worker_threads

    set_worker_threads(threads)
    queue.put((key, _STARTED, os.getpid()))
    return unit(lambda news: queue.put((key, news, None)))


class RayPool:
    """Runs units as Ray tasks on ``cluster`` (:meth:`run`, as :class:`ProcessPool`'s).

    Args:
        cluster: ``"ray"``, ``"auto"`` or ``"ray://HOST:PORT"`` (:func:`connect`).
        workers: how many units the work is split for (trial ranges of algorithms with
            independent learners); default the cluster's CPUs divided by ``threads``.
        threads: CPUs (torch and BLAS threads) each unit asks Ray for.
        retries: how often Ray reruns a unit whose worker process or node died.
    """

    def __init__(self, cluster: str, *, workers: int | None = None, threads: int = 1, retries: int = 3) -> None:
        import ray

        connect(cluster)
        self.threads, self.retries = threads, retries
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = max(1, cpus // threads) if workers is None else workers

    def run(
        self,
        units: Mapping[Hashable, Callable],
        *,
        done: Callable[[Hashable, Any], None],
        failed: Callable[[Hashable, Exception], None] = lambda key, exc: None,
        news: Callable[[Hashable, Any], None] = lambda key, news: None,
    ) -> None:
        """Run every unit; ``done(key, result)`` as each one ends, ``news(key, value)`` for each
        ``report(value)``. A unit's exception is raised here after ``failed(key, exc)``, once
        the other units are cancelled; a unit whose worker died more than ``retries`` times
        raises a ``RuntimeError`` that names it."""
        import ray
        from ray.util.queue import Empty, Queue

        if not units:
            return
        queue = Queue()
        task = ray.remote(num_cpus=self.threads, max_retries=self.retries)(_call)
        refs = {task.remote(key, unit, queue, self.threads): key for key, unit in units.items()}
        starts: dict[Hashable, int] = {}
        try:
            while True:  # the queue is read once more after the last unit ended: its news may come last
                for key, value, pid in _drain(queue, Empty):
                    if value != _STARTED:
                        news(key, value)
                        continue
                    starts[key] = starts.get(key, 0) + 1
                    if starts[key] > 1:
                        warnings.warn(f"the Ray worker running {key} died; Ray runs it again (attempt "
                                      f"{starts[key]}, pid {pid}) from what it saved: the results stay the same",
                                      RuntimeWarning, stacklevel=2)
                if not refs:
                    break
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.2)
                for ref in ready:
                    key = refs.pop(ref)
                    done(key, self._result(ref, key, failed))
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)
            ray.kill(queue.actor)

    def _result(self, ref, key: Hashable, failed: Callable[[Hashable, Exception], None]) -> Any:
        import ray

        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:  # the unit raised: raise its own exception
            cause = exc.as_instanceof_cause()
            failed(key, cause)
            raise cause from None
        except ray.exceptions.RayError as exc:  # its worker or node died more often than retries
            error = RuntimeError(f"Ray lost the worker running {key} {self.retries + 1} times ({type(exc).__name__}); "
                                 "its checkpoints stay for a resume")
            failed(key, error)
            raise error from exc


def _drain(queue, empty) -> list[tuple]:
    """Every message waiting in ``queue`` now."""
    out = []
    while True:
        try:
            out.append(queue.get_nowait())
        except empty:
            return out
