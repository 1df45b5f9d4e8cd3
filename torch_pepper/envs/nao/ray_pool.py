"""NaoRayPool: :class:`~torch_pepper.envs.nao.NaoRolloutPool`'s episodes on Ray actors, one
simulator each, kept alive between calls.

The episodes are laid out over the actors exactly as over the local pool's processes
(episode ``i`` of ``N`` on actor ``i // ceil(N / workers)``), so a run with as many actors
as local workers gives the same episodes. An actor that dies (its process or its node) is
replaced by a fresh one, which runs the dead one's episodes of that call again, with one
warning naming it; the other actors' episodes are kept.

Why actors and not torchrl's ``RayCollector``: a NAO episode is five movement steps and a
hold that the simulator runs as one call (``episode_from_actions``); a collector would ship
every step's TensorDict to the driver. (The same reason as the local pool's, which is not
torchrl's ``ParallelEnv``.)
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict

from .pool import NaoRolloutPool
from .settings import NaoSimSettings

__all__ = ["NaoRayPool"]


class _Simulator:
    """A Ray actor: one :class:`~torch_pepper.envs.nao.NaoOneLegEnv` of ``m`` robots."""

    def __init__(self, settings: NaoSimSettings) -> None:
        torch.set_num_threads(1)
        self.settings, self.env, self.m = settings, None, None

    def episodes(self, actions: torch.Tensor) -> TensorDict:
        from .env import NaoOneLegEnv  # builds pybullet (banner-free) in the actor's process

        m = actions.shape[0]
        if self.m != m:
            if self.env is not None:
                self.env.close()
            self.env, self.m = NaoOneLegEnv([m], settings=self.settings), m
        td = self.env.episode_from_actions(actions)
        td.names = None
        return td


class NaoRayPool(NaoRolloutPool):
    """:class:`NaoRolloutPool` on ``workers`` Ray actors of ``cluster`` (``"ray"``, ``"auto"``,
    ``"ray://HOST:PORT"``; default ``workers``: the cluster's CPUs), ``retries`` replacements
    of dead actors per call."""

    def __init__(self, cluster: str, workers: int | None = None, *, settings: NaoSimSettings | None = None,
                 retries: int = 3) -> None:
        import ray

        from ...cluster import connect

        connect(cluster)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        super().__init__(cpus if workers is None else workers, settings=settings)
        self.retries = retries
        self._actors: list = []

    def _actor(self):
        import ray

        return ray.remote(num_cpus=1, max_restarts=0)(_Simulator).remote(self.settings)

    def _ensure(self, m: int) -> None:
        """Actors running, for episodes of ``m`` robots each (they build their simulators at
        the first call of that size)."""
        if not self._actors:
            self._actors = [self._actor() for _ in range(self.workers)]
        self._batch = m  # the actors keep simulators of the largest call's size, as the local workers do

    def _simulate(self, padded: torch.Tensor, m: int, doing: list[str]) -> list[TensorDict]:
        import ray

        self._ensure(m)
        calls = {i: self._actors[i].episodes.remote(padded[i]) for i in range(self.workers)}
        parts: dict[int, TensorDict] = {}
        lost = 0
        while calls:
            i, ref = next(iter(calls.items()))
            try:
                parts[i] = ray.get(ref)
                del calls[i]
            except ray.exceptions.RayActorError as exc:
                lost += 1
                if lost > self.retries:
                    raise RuntimeError(f"NaoRayPool actor {i} died {lost} times in one call, last while "
                                       f"{doing[i]}") from exc
                warnings.warn(f"NaoRayPool actor {i} died while {doing[i]}; a fresh actor runs them again",
                              RuntimeWarning, stacklevel=3)
                self._actors[i] = self._actor()
                calls[i] = self._actors[i].episodes.remote(padded[i])
        return [parts[i] for i in range(self.workers)]

    def kill_actor(self, i: int) -> None:
        """End actor ``i`` at once, as a lost node would (for tests and drills)."""
        import ray

        ray.kill(self._actors[i], no_restart=True)

    def close(self) -> None:
        import ray

        for actor in self._actors:
            ray.kill(actor)
        self._actors, self._batch = [], None
