"""NaoRolloutPool: whole NAO episodes spread over worker processes that the pool owns.

The pool starts its workers itself (``multiprocessing``, "spawn") rather than through
torchrl's ``ParallelEnv``: ``ParallelEnv`` exchanges TensorDicts with every worker at
every movement step and gives no public access to its worker processes, whose pids and
exit codes the pool needs to say which worker died. Here each worker owns one
:class:`~torch_pepper.envs.nao.NaoOneLegEnv` and runs whole episodes with its
``episode_from_actions`` (the task's one step loop): one message each way per call.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import pickle
import traceback
from multiprocessing.connection import wait

import torch
from tensordict import TensorDict

from .env import expand_theta
from .model import NUM_STEPS, actions_from_theta
from .settings import NaoSimSettings

__all__ = ["NaoRolloutPool"]


# Messages travel as plain pickles (tensors copied by value, a few kB a call). A bare
# ``Connection.send`` of a tensor goes through torch's multiprocessing reductions, which
# share its storage by passing a file descriptor through a resource-sharer handshake; a
# worker killed during that handshake left both sides waiting for each other for good.
def _put(conn, obj) -> None:
    conn.send_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _get(conn):
    return pickle.loads(conn.recv_bytes())


def _worker_main(conn, settings: NaoSimSettings) -> None:
    """A worker process: ``("build", m)`` -> a fresh env of ``m`` robots; ``("episodes", actions
    (m, T, 26))`` -> their TensorDict ``[m, T]``; ``("close",)`` -> exit."""
    torch.set_num_threads(1)
    from .env import NaoOneLegEnv  # builds pybullet (banner-free) in this process

    env = None
    try:
        while True:
            msg = _get(conn)
            if msg[0] == "close":
                break
            try:
                if msg[0] == "build":
                    if env is not None:
                        env.close()
                    env = None
                    env = NaoOneLegEnv([msg[1]], settings=settings)
                    _put(conn, ("ok", None))
                else:
                    td = env.episode_from_actions(msg[1])
                    td.names = None
                    _put(conn, ("ok", td))
            except Exception:  # noqa: BLE001 - reported to the parent, which names this worker
                _put(conn, ("error", traceback.format_exc(limit=-3)))
    except (EOFError, OSError, KeyboardInterrupt):  # the parent is gone
        pass
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()


def _task_of(first: int, end: int, n: int) -> str:
    """What a worker with episodes ``first..end-1`` of ``n`` is doing, for error messages."""
    if first >= end:
        return f"standing by (no episode of its own) in a call of {n} episode{'s' * (n != 1)}"
    if end - first == 1:
        return f"simulating episode {first} of {n}"
    return f"simulating episodes {first}-{end - 1} of {n}"


class NaoRolloutPool:
    """Spread :meth:`NaoOneLegEnv.episode` over ``workers`` processes; bit-identical results.

    Each worker process owns one :class:`~torch_pepper.envs.nao.NaoOneLegEnv` of batch
    ``[m]`` (``m = ceil(N / workers)`` for the largest ``N`` episodes asked for so far) with
    its own pybullet client. Episode ``i`` of a call with ``N`` episodes runs on worker
    ``i // ceil(N / workers)``; spare slots get all-NaN actions, which the env treats as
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
    1234, exit code -9) died while simulating episodes 10-19 of 20; ..."``, counted from 0); the pool then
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
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.settings = NaoSimSettings() if settings is None else settings
        if not isinstance(self.settings, NaoSimSettings):
            raise ValueError(f"settings must be a NaoSimSettings, got {type(self.settings).__name__}")
        self.mp_start_method = mp_start_method
        self._procs: list = []
        self._conns: list = []
        self._batch: int | None = None

    # ---------------------------------------------------------------- workers
    @property
    def worker_processes(self) -> list:
        """The worker ``multiprocessing.Process`` objects (empty before :meth:`start`)."""
        return list(self._procs)

    @property
    def worker_pids(self) -> list[int]:
        return [w.pid for w in self._procs]

    def _describe(self, i: int) -> str:
        w = self._procs[i]
        with contextlib.suppress(ValueError, AssertionError):  # a closed process object
            w.join(timeout=1.0 if not w.is_alive() else 0)
        code = "" if w.exitcode is None else f", exit code {w.exitcode}"
        return f"NaoRolloutPool worker {i} (pid {w.pid}{code})"

    def _failure(self, i: int, doing: str, error: str | None = None) -> RuntimeError:
        """Stop every worker; the error that names worker ``i`` and what it was ``doing``."""
        who = self._describe(i)
        self._abandon()
        if error is None:
            return RuntimeError(f"{who} died while {doing}; the pool restarts its workers on the next call")
        return RuntimeError(f"{who} failed while {doing}; the pool restarts its workers on the next "
                            f"call. The worker's error:\n{error}")

    def _send(self, i: int, msg: tuple, doing: str) -> None:
        if not self._procs[i].is_alive():
            raise self._failure(i, f"idle between calls (found dead before {doing})")
        try:
            _put(self._conns[i], msg)
        except (BrokenPipeError, EOFError, OSError):
            raise self._failure(i, doing) from None

    def _receive(self, i: int, doing: str):
        conn, proc = self._conns[i], self._procs[i]
        wait([conn, proc.sentinel])
        try:
            if not conn.poll():  # the sentinel fired first: the process has ended
                raise EOFError
            status, payload = _get(conn)
        except (EOFError, OSError):
            raise self._failure(i, doing) from None
        if status == "error":
            raise self._failure(i, doing, payload)
        return payload

    def _ensure(self, m: int) -> None:
        """Workers running, each with an env of ``m`` robots."""
        if not self._procs:
            ctx = mp.get_context(self.mp_start_method)
            for i in range(self.workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker_main, args=(child, self.settings), daemon=True,
                                   name=f"NaoRolloutPool-{i}")
                proc.start()
                child.close()
                self._procs.append(proc)
                self._conns.append(parent)
        if self._batch != m:
            doing = f"building its simulator for {m} robots"
            for i in range(self.workers):
                self._send(i, ("build", m), doing)
            for i in range(self.workers):
                self._receive(i, doing)
            self._batch = m

    def start(self, rollouts: int) -> None:
        """Start the workers for episodes of ``rollouts`` robots (done lazily otherwise)."""
        self._ensure(max(math.ceil(rollouts / self.workers), self._batch or 0))

    def _abandon(self) -> None:
        procs, conns = self._procs, self._conns
        self._procs, self._conns, self._batch = [], [], None
        for w in procs:
            with contextlib.suppress(ValueError, AssertionError, OSError):
                if w.is_alive():
                    w.kill()
                w.join(timeout=5)
        for c in conns:
            c.close()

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
        m = max(c, self._batch or 0)
        actions = actions_from_theta(theta).to(torch.float32).reshape(n, NUM_STEPS, -1)
        padded = torch.full((self.workers, m, NUM_STEPS, actions.shape[-1]), float("nan"))
        slot = torch.arange(n)
        padded[slot // c, slot % c] = actions
        doing = [_task_of(i * c, min(n, (i + 1) * c), n) for i in range(self.workers)]
        parts = self._simulate(padded, m, doing)
        out = torch.stack(parts, dim=0)[slot // c, slot % c]  # [n, T]
        out = out.reshape(*batch, NUM_STEPS)
        out.names = [None] * len(batch) + ["time"]
        out.set(("exploration", "theta"), expand_theta(theta))
        return out

    def _simulate(self, padded: torch.Tensor, m: int, doing: list[str]) -> list[TensorDict]:
        """Worker ``i``'s episodes of the actions ``padded[i]`` (``(m, T, 26)``), for every ``i``."""
        self._ensure(m)
        for i in range(self.workers):
            self._send(i, ("episodes", padded[i]), doing[i])
        return [self._receive(i, doing[i]) for i in range(self.workers)]

    def close(self) -> None:
        """Stop the workers (they exit on their own; any still running after 5 s are killed)."""
        for conn in self._conns:
            with contextlib.suppress(Exception):
                _put(conn, ("close",))
        for w in self._procs:
            with contextlib.suppress(Exception):
                w.join(timeout=5)
        self._abandon()

    def __enter__(self) -> NaoRolloutPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()
