"""NaoRayPool: :class:`~torch_pepper.envs.nao.NaoRolloutPool`'s episodes on Ray actors, one
simulator each, kept alive between calls.

The actors take the episodes from one queue, as the local pool's processes do, and an
episode's result does not depend on which simulator ran it, so any number of actors gives the
local pool's episodes bit for bit. An actor that dies (its process or its node) is replaced by
a fresh one, which runs the dead one's episode again, with one warning naming it; the other
actors' episodes are kept (:class:`~torch_pepper.envs.ray_player_pool.RayPlayerPool`).

Why actors and not torchrl's ``RayCollector``: a NAO episode is five movement steps and a
hold that the simulator runs as one call (``episode_from_actions``); a collector would ship
every step's TensorDict to the driver.
"""

from __future__ import annotations

from functools import partial

from ..ray_player_pool import RayPlayerPool
from .pool import NaoRolloutPool, _check_settings, _Robots
from .settings import NaoSimSettings

__all__ = ["NaoRayPool"]


class NaoRayPool(NaoRolloutPool):
    """:class:`NaoRolloutPool` on ``workers`` Ray actors of ``cluster`` (``"ray"``, ``"auto"``,
    ``"ray://HOST:PORT"``; default ``workers``: the cluster's CPUs), ``retries`` replacements
    of dead actors per call."""

    def __init__(self, cluster: str, workers: int | None = None, *, settings: NaoSimSettings | None = None,
                 retries: int = 3) -> None:
        self.settings = _check_settings(settings)
        self.players = RayPlayerPool(cluster, workers, partial(_Robots, settings=self.settings), label="NaoRayPool",
                                     retries=retries)
        self.workers = self.players.workers

    @property
    def worker_processes(self) -> list:
        return []

    @property
    def worker_pids(self) -> list[int]:
        return []

    def kill_actor(self, i: int) -> None:
        """End actor ``i`` at once, as a lost node would (for tests and drills)."""
        self.players.kill_actor(i)
