"""Players on the actors of a Ray cluster: :class:`RayPlayerPool`, with the call API of
:class:`~torch_pepper.pools.players.PlayerPool` (``play`` and ``play_each``; see there
for players and the two ways of handing out work)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

from .players import close_player

__all__ = ["RayPlayerPool"]


class _Actor:
    """A Ray actor keeping one player, rebuilt when the size of the calls changes."""

    def __init__(self, build: Callable[[int], Any]) -> None:
        import torch

        torch.set_num_threads(1)
        self.build, self.player, self.size = build, None, None

    def play(self, m: int, payload):
        if self.size != m:
            close_player(self.player)
            self.player = None
            self.player, self.size = self.build(m), m
        return self.player(payload)


class RayPlayerPool:
    """:class:`PlayerPool`'s calls on ``workers`` Ray actors of ``cluster`` (``"ray"``,
    ``"auto"``, ``"ray://HOST:PORT"``; default ``workers``: the cluster's CPUs), one CPU each.

    An actor that dies (its process or its node) is replaced by a fresh one, which plays the
    dead one's payload of that call again, with one warning naming it (``"<label> actor 0
    died while <doing[0]>; a fresh actor runs it again"``); the other actors' results are
    kept. More than ``retries`` deaths in one call raise a ``RuntimeError``.
    """

    def __init__(self, cluster: str, workers: int | None, build: Callable[[int], Any], *,
                 label: str = "RayPlayerPool", retries: int = 3) -> None:
        import ray

        from ..cluster import connect

        connect(cluster)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = cpus if workers is None else int(workers)
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        self.build, self.label, self.retries = build, label, retries
        self._actors: list = []
        self.size: int | None = None

    def _actor(self):
        import ray

        return ray.remote(num_cpus=1, max_restarts=0)(_Actor).remote(self.build)

    def start(self, m: int) -> None:
        """Actors running, for calls of size ``m`` (they build their players at the first call of it)."""
        if not self._actors:
            self._actors = [self._actor() for _ in range(self.workers)]
        self.size = m

    def play(self, payloads: list, m: int, doing: list[str]) -> list:
        """:meth:`PlayerPool.play` on the actors: actor ``i`` plays ``payloads[i]``."""
        mine = [iter([i]) for i in range(self.workers)]
        return self._serve(payloads, m, doing, lambda a: next(mine[a], None))

    def play_each(self, items: list, m: int, doing: list[str], call: str) -> list:
        """:meth:`PlayerPool.play_each` on the actors: each takes the next item when it
        returns its last. ``call`` is not needed here (a dead idle actor is replaced when it
        gets work)."""
        queue = iter(range(len(items)))
        return self._serve(items, m, doing, lambda a: next(queue, None))

    def _serve(self, items: list, m: int, doing: list[str], take: Callable[[int], int | None]) -> list:
        """``items`` played on the actors: a free actor ``a`` plays item ``take(a)`` (None:
        nothing more for it). A dead actor is replaced and its item played again by the fresh
        one, with one warning; more than ``retries`` deaths raise a ``RuntimeError``."""
        import ray

        self.start(m)
        results: list = [None] * len(items)
        pending: dict = {}  # object ref -> (actor, item)

        def hand(a: int, j: int | None) -> None:
            if j is not None:
                pending[self._actors[a].play.remote(m, items[j])] = (a, j)

        for a in range(self.workers):
            hand(a, take(a))
        lost = 0
        while pending:
            [ref], _ = ray.wait(list(pending), num_returns=1)
            a, j = pending.pop(ref)
            try:
                results[j] = ray.get(ref)
            except ray.exceptions.RayActorError as exc:
                lost += 1
                if lost > self.retries:
                    raise RuntimeError(f"{self.label} actor {a} died {lost} times in one call, last while "
                                       f"{doing[j]}") from exc
                warnings.warn(f"{self.label} actor {a} died while {doing[j]}; a fresh actor runs it again",
                              RuntimeWarning, stacklevel=4)
                self._actors[a] = self._actor()
                hand(a, j)
                continue
            hand(a, take(a))
        return results

    def kill_actor(self, i: int) -> None:
        """End actor ``i`` at once, as a lost node would (for tests and drills)."""
        import ray

        ray.kill(self._actors[i], no_restart=True)

    def close(self) -> None:
        import ray

        for actor in self._actors:
            ray.kill(actor)
        self._actors, self.size = [], None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
