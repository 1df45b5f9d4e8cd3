"""NaoRolloutPool: whole NAO episodes spread over worker processes that the pool owns.

The workers are a :class:`~torch_pepper.envs.player_pool.PlayerPool` (there: why not torchrl's
``ParallelEnv``): each worker owns one :class:`~torch_pepper.envs.nao.NaoOneLegEnv` and runs
whole episodes with its ``episode_from_actions``, one message each way per call.
"""

from __future__ import annotations

import math
from functools import partial

import torch
from tensordict import TensorDict

from ..player_pool import PlayerPool
from .env import expand_theta
from .model import NUM_STEPS, actions_from_theta
from .settings import NaoSimSettings

__all__ = ["NaoRolloutPool"]


class _Robots:
    """A worker's player: an env of ``m`` robots; ``player(actions (m, T, 26))`` -> TensorDict ``[m, T]``."""

    def __init__(self, m: int, settings: NaoSimSettings) -> None:
        from .env import NaoOneLegEnv  # builds pybullet (banner-free) in the worker's process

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


def _task_of(worker: int, workers: int, n: int) -> str:
    """What worker ``worker`` of ``workers`` (episodes ``worker, worker + workers, ...`` of ``n``)
    is doing, for error messages."""
    mine = range(worker, n, workers)
    if not mine:
        return f"standing by (no episode of its own) in a call of {n} episode{'s' * (n != 1)}"
    if len(mine) == 1:
        return f"simulating episode {mine[0]} of {n}"
    if len(mine) <= 3:
        return f"simulating episodes {', '.join(map(str, mine))} of {n}"
    return f"simulating episodes {mine[0]}, {mine[1]}, ..., {mine[-1]} of {n}"


class NaoRolloutPool:
    """Spread :meth:`NaoOneLegEnv.episode` over ``workers`` processes; bit-identical results.

    Each worker process owns one :class:`~torch_pepper.envs.nao.NaoOneLegEnv` of batch
    ``[m]`` (``m = ceil(N / workers)`` for the largest ``N`` episodes asked for so far) with
    its own pybullet client. Episode ``i`` of a call runs on worker ``i % workers`` (the
    episodes are dealt out in turn, so every worker gets its share of each trial's
    rollouts, and trials that fall early or late load the workers alike); spare slots get all-NaN actions, which the env treats as
    idle (nothing simulated), so a smaller call (the mean policies between iterations)
    reuses the workers. When ``m`` grows, every worker builds a fresh env (a fresh pybullet
    client). The actions come from :func:`~torch_pepper.envs.nao.actions_from_theta` as in
    :meth:`NaoOneLegEnv.episode`, and every robot starts from the same saved standing
    state, so the result is bit-identical to the single-process ``episode`` of the same
    batch. (An episode's result can depend at the 1e-7 level -- ~1e-5 relative in the
    exponential reward -- on which episode the same pybullet client simulated just before
    it: ``restoreState`` keeps some solver state. A small call, whose episodes run alone in
    their workers, equals each episode run alone in a fresh env bit for bit.)

    A worker that dies (killed, crashed) or raises makes :meth:`episode` raise a
    ``RuntimeError`` that names it and what it was doing (``"NaoRolloutPool worker 1 (pid
    1234, exit code -9) died while simulating episodes 1, 3, ..., 19 of 20; ..."``, counted from 0); the pool then
    stops all its workers and the next :meth:`episode` call starts fresh ones, so a caller
    may catch the error and retry, or stop and save.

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

    def start(self, rollouts: int) -> None:
        """Start the workers for episodes of ``rollouts`` robots (done lazily otherwise)."""
        self.players.start(max(math.ceil(rollouts / self.workers), self.players.size or 0))

    # ---------------------------------------------------------------- episodes
    def episode(self, theta: torch.Tensor) -> TensorDict:
        """Same result as ``NaoOneLegEnv(theta.shape[:-2]).episode(theta)``, in parallel.

        ``theta``: ``(*batch, 26, p)`` -> TensorDict ``[*batch, T]`` (last dim "time").
        """
        theta = torch.as_tensor(theta)
        batch = tuple(theta.shape[:-2])
        n = int(math.prod(batch))
        c = math.ceil(n / self.workers)  # active slots per worker
        # keep the workers of the largest batch so far: smaller calls (the mean policy's
        # evaluation between iterations) fill the spare slots with idle all-NaN actions,
        # which simulate nothing, instead of rebuilding the workers' envs at another size
        m = max(c, self.players.size or 0)
        actions = actions_from_theta(theta).to(torch.float32).reshape(n, NUM_STEPS, -1)
        padded = torch.full((self.workers, m, NUM_STEPS, actions.shape[-1]), float("nan"))
        i = torch.arange(n)
        worker, slot = i % self.workers, i // self.workers
        padded[worker, slot] = actions
        doing = [_task_of(w, self.workers, n) for w in range(self.workers)]
        parts = self.players.play(list(padded), m, doing)
        out = torch.stack(parts, dim=0)[worker, slot]  # [n, T]
        out = out.reshape(*batch, NUM_STEPS)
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
