"""Players spread over workers: :class:`PlayerPool` (processes the pool owns); its twin on the
actors of a Ray cluster, with the same call API, is
:class:`~torch_pepper.pools.ray_players.RayPlayerPool`.

A *player* is what a worker keeps between calls: ``build(m)`` (a picklable callable, run in
the worker) returns one for ``m`` rows, e.g. a simulator of ``m`` robots, and
``player(payload)`` plays one call's share (its ``close()``, if it has one, runs when the
worker rebuilds or stops). Two ways to hand out the work, both returning the results in
order:

- ``pool.play(payloads, m, doing)`` hands ``payloads[i]`` to worker ``i``'s player of size
  ``m``: one message each way per worker and call (a whole pass of a vector env's episodes,
  whose rows must stay together, is one call, not one exchange per step);
- ``pool.play_each(items, m, doing, call)`` is a queue: each worker takes the next item as
  soon as it has played its last, so items of uneven cost (episodes that end at a fall)
  keep every worker busy until the queue is empty. Which worker plays an item depends on
  timing, so a player must give an item's result independently of what it played before.

``doing[i]`` says what worker (or item) ``i`` was doing, for the error or warning that names
a worker that died.

Why not torchrl's ``ParallelEnv`` or its Ray collector: those exchange a TensorDict with every
worker at every step (or stream a policy's steps to the driver), where these tasks' workers
need only the parameters of whole episodes; and ``ParallelEnv`` gives no public access to
its processes, whose pids and exit codes the error messages name.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import pickle
import traceback
from collections.abc import Callable
from multiprocessing.connection import wait
from typing import Any

__all__ = ["PlayerPool"]


# Messages travel as plain pickles (tensors copied by value). A bare ``Connection.send`` of a
# tensor goes through torch's multiprocessing reductions, which share its storage by passing
# a file descriptor through a resource-sharer handshake; a worker killed during that
# handshake left both sides waiting for each other for good.
def _put(conn, obj) -> None:
    conn.send_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _get(conn):
    return pickle.loads(conn.recv_bytes())


def close_player(player) -> None:
    close = getattr(player, "close", None)
    if callable(close):
        with contextlib.suppress(Exception):
            close()


def _worker_main(conn, build: Callable[[int], Any]) -> None:
    """A worker process: ``("build", m)`` -> a fresh player ``build(m)``; ``("play", payload)``
    -> ``player(payload)``; ``("close",)`` -> exit."""
    import torch

    torch.set_num_threads(1)
    player = None
    try:
        while True:
            msg = _get(conn)
            if msg[0] == "close":
                break
            try:
                if msg[0] == "build":
                    close_player(player)
                    player = None
                    player = build(msg[1])
                    _put(conn, ("ok", None))
                else:
                    _put(conn, ("ok", player(msg[1])))
            except Exception:  # noqa: BLE001 - reported to the parent, which names this worker
                _put(conn, ("error", traceback.format_exc(limit=-3)))
    except (EOFError, OSError, KeyboardInterrupt):  # the parent is gone
        pass
    finally:
        close_player(player)


class PlayerPool:
    """``workers`` processes (spawned), each keeping one player ``build(m)``.

    The workers start at the first :meth:`play` (or :meth:`start`); when ``m`` changes,
    every worker builds a fresh player. A worker that dies (killed, crashed) or raises
    makes :meth:`play` raise a ``RuntimeError`` that names it and what it was doing
    (``"<label> worker 1 (pid 1234, exit code -9) died while <doing[1]>; ..."``, counted
    from 0); the pool then stops all its workers, and the next call starts fresh ones, so
    a caller may catch the error and retry, or stop and save.

    Args:
        workers: number of worker processes.
        build: picklable ``build(m) -> player``, called in each worker.
        label: the pool's name in messages.
        mp_start_method: multiprocessing start method ("spawn" default: safe with torch
            threads and simulators that keep global state).
    """

    def __init__(self, workers: int, build: Callable[[int], Any], *, label: str = "PlayerPool",
                 mp_start_method: str = "spawn") -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.build, self.label = int(workers), build, label
        self.mp_start_method = mp_start_method
        self._procs: list = []
        self._conns: list = []
        self.size: int | None = None
        """``m``: the size of the workers' players (None before they start)."""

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
        return f"{self.label} worker {i} (pid {w.pid}{code})"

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

    def start(self, m: int) -> None:
        """Workers running, each with a player of size ``m``."""
        if not self._procs:
            ctx = mp.get_context(self.mp_start_method)
            for i in range(self.workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker_main, args=(child, self.build), daemon=True,
                                   name=f"{self.label}-{i}")
                proc.start()
                child.close()
                self._procs.append(proc)
                self._conns.append(parent)
        if self.size != m:
            doing = f"building its player of size {m}"
            for i in range(self.workers):
                self._send(i, ("build", m), doing)
            for i in range(self.workers):
                self._receive(i, doing)
            self.size = m

    def play(self, payloads: list, m: int, doing: list[str]) -> list:
        """``[player_i(payloads[i]) for each worker i]``, the players of size ``m``, in parallel."""
        self.start(m)
        for i in range(self.workers):
            self._send(i, ("play", payloads[i]), doing[i])
        return [self._receive(i, doing[i]) for i in range(self.workers)]

    def play_each(self, items: list, m: int, doing: list[str], call: str) -> list:
        """``[player(item) for item in items]``, the players of size ``m``, as a queue: each
        worker takes the next item when it returns its last. ``doing[j]`` describes item
        ``j``, ``call`` the whole call (for a worker found dead before it got an item)."""
        self.start(m)
        for w in range(self.workers):  # a worker that died idle is named now, not when it gets work
            if not self._procs[w].is_alive():
                raise self._failure(w, f"idle between calls (found dead before {call})")
        results: list = [None] * len(items)
        busy: dict[int, int] = {}  # worker -> the item it is playing
        queue = iter(range(len(items)))

        def hand(w: int) -> None:
            j = next(queue, None)
            if j is not None:
                self._send(w, ("play", items[j]), doing[j])
                busy[w] = j

        for w in range(self.workers):
            hand(w)
        while busy:
            ready = set(wait([x for w in busy for x in (self._conns[w], self._procs[w].sentinel)]))
            for w in [w for w in busy if self._conns[w] in ready or self._procs[w].sentinel in ready]:
                j = busy.pop(w)
                results[j] = self._receive(w, doing[j])
                hand(w)
        return results

    def _abandon(self) -> None:
        procs, conns = self._procs, self._conns
        self._procs, self._conns, self.size = [], [], None
        for w in procs:
            with contextlib.suppress(ValueError, AssertionError, OSError):
                if w.is_alive():
                    w.kill()
                w.join(timeout=5)
        for c in conns:
            c.close()

    def close(self) -> None:
        """Stop the workers (they exit on their own; any still running after 5 s are killed)."""
        for conn in self._conns:
            with contextlib.suppress(Exception):
                _put(conn, ("close",))
        for w in self._procs:
            with contextlib.suppress(Exception):
                w.join(timeout=5)
        self._abandon()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()
