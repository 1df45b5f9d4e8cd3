"""NAO episodes in other processes: :class:`NaoRolloutPool` (worker processes that the pool
owns) and :class:`NaoRayPool` (Ray actors).

The workers are a :class:`~torch_pepper.pools.players.PlayerPool` (there: why not torchrl's
``ParallelEnv``): each worker owns a one-robot :class:`~torch_pepper.envs.nao.NaoOneLegEnv` and
runs whole episodes with its ``episode_from_actions``, one episode per message, taken from a
queue.

NaoRayPool keeps one simulator per Ray actor, alive between calls.

The actors take the episodes from one queue, as the local pool's processes do, and an
episode's result does not depend on which simulator ran it, so any number of actors gives the
local pool's episodes bit for bit. An actor that dies (its process or its node) is replaced by
a fresh one, which runs the dead one's episode again, with one warning naming it; the other
actors' episodes are kept (:class:`~torch_pepper.pools.ray_players.RayPlayerPool`).

Why actors and not torchrl's ``RayCollector``: a NAO episode is five movement steps and a
hold that the simulator runs as one call (``episode_from_actions``); a collector would ship
every step's TensorDict to the driver.
"""

from __future__ import annotations

import math
from functools import partial

import torch
from tensordict import TensorDict

from ..pools.players import PlayerPool
from ..pools.ray_players import RayPlayerPool
from ..envs.nao.env import expand_theta
from ..envs.nao.model import NUM_STEPS, actions_from_theta
from ..envs.nao.settings import NaoSimSettings

__all__ = ["NaoRayPool", "NaoRolloutPool"]


class _Robots:
    """A worker's player: an env of ``m`` robots; ``player(actions (m, T, 26))`` -> TensorDict ``[m, T]``."""

    def __init__(self, m: int, settings: NaoSimSettings) -> None:
        from ..envs.nao.env import NaoOneLegEnv  # builds pybullet (banner-free) in the worker's process

        self.env = NaoOneLegEnv([m], settings=settings)

    def __call__(self, actions: torch.Tensor) -> TensorDict:
        td = self.env.episode_from_actions(actions)
        td.names = None
        return td

    def close(self) -> None:
        self.env.close()


def _check_settings(settings: NaoSimSettings | None) -> NaoSimSettings:
    settings = NaoSimSettings() if settings is None else settings
    if not isinstance(settings, NaoSimSettings):
        raise ValueError(f"settings must be a NaoSimSettings, got {type(settings).__name__}")
    return settings


class NaoRolloutPool:
    """Spread :meth:`NaoOneLegEnv.episode` over ``workers`` processes; bit-identical results.

    Each worker process owns one :class:`~torch_pepper.envs.nao.NaoOneLegEnv` of one robot
    with its own pybullet client, kept between calls. The episodes of a call form a queue:
    each worker takes the next episode as soon as it has finished its last, so episodes that
    end early (a fall) do not leave a worker idle while another still has a share to run
    (:meth:`PlayerPool.play_each`). Every episode starts from the same saved standing state
    and its actions come from :func:`~torch_pepper.envs.nao.actions_from_theta` as in
    :meth:`NaoOneLegEnv.episode`; an episode simulated start to finish does not depend on
    what its client simulated before (``episode_from_actions``; tested), so the result is
    bit-identical to the single-process ``episode`` of the same batch, whichever worker
    played which episode.

    A worker that dies (killed, crashed) or raises makes :meth:`episode` raise a
    ``RuntimeError`` that names it and what it was doing (``"NaoRolloutPool worker 1 (pid
    1234, exit code -9) died while simulating episode 7 of 20; ..."``, counted from 0); the
    pool then stops all its workers and the next :meth:`episode` call starts fresh ones, so a
    caller may catch the error and retry, or stop and save.

    Args:
        workers: number of worker processes.
        settings: the :class:`NaoSimSettings` of every worker's simulator.
        mp_start_method: multiprocessing start method ("spawn" default: safe with torch
            threads and pybullet).
    """

    def __init__(self, workers: int = 2, *, settings: NaoSimSettings | None = None,
                 mp_start_method: str = "spawn") -> None:
        self.settings = _check_settings(settings)
        self.players = PlayerPool(workers, partial(_Robots, settings=self.settings), label="NaoRolloutPool",
                                  mp_start_method=mp_start_method)
        self.workers = self.players.workers

    @property
    def worker_processes(self) -> list:
        """The worker ``multiprocessing.Process`` objects (empty before :meth:`start`)."""
        return self.players.worker_processes

    @property
    def worker_pids(self) -> list[int]:
        return self.players.worker_pids

    def start(self) -> None:
        """Start the workers, each with its one-robot env (done lazily otherwise)."""
        self.players.start(1)

    # ---------------------------------------------------------------- episodes
    def episode(self, theta: torch.Tensor) -> TensorDict:
        """Same result as ``NaoOneLegEnv(theta.shape[:-2]).episode(theta)``, in parallel.

        ``theta``: ``(*batch, 26, p)`` -> TensorDict ``[*batch, T]`` (last dim "time").
        """
        theta = torch.as_tensor(theta)
        batch = tuple(theta.shape[:-2])
        n = int(math.prod(batch))
        actions = actions_from_theta(theta).to(torch.float32).reshape(n, 1, NUM_STEPS, -1)
        doing = [f"simulating episode {i} of {n}" for i in range(n)]
        parts = self.players.play_each(list(actions), 1, doing, f"a call of {n} episode{'s' * (n != 1)}")
        out = torch.cat(parts, dim=0).reshape(*batch, NUM_STEPS)
        out.names = [None] * len(batch) + ["time"]
        out.set(("exploration", "theta"), expand_theta(theta))
        return out

    def close(self) -> None:
        """Stop the workers (they exit on their own; any still running after 5 s are killed)."""
        self.players.close()

    def __enter__(self) -> NaoRolloutPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
