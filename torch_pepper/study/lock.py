"""A lock held in an Optuna storage, so that processes on any machine that reach the same
storage (an RDB by URL, or the gRPC proxy) take turns: :class:`StorageLock`.

The lock is a study of its own, ``"<name>:lock"``: creating a study whose name exists fails
in every Optuna storage (a unique constraint in the RDB storages, checked under the server's
lock behind the gRPC proxy), so exactly one process holds it; releasing deletes it. The holder
writes ``{"host", "pid", "token"}`` into it; a lock left by a killed process is taken over at
once when its holder ran on this host (its pid is gone), else once it has stood unchanged for
``lease`` seconds (a holder keeps it for milliseconds: one ask, one tell or one update).
"""

from __future__ import annotations

import os
import socket
import time
import uuid

__all__ = ["LockTimeout", "StorageLock"]

HOST = socket.gethostname()


class LockTimeout(TimeoutError):
    """The lock stayed held by another live process for longer than the wait allowed."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class StorageLock:
    """A mutual-exclusion lock in ``storage`` (any :class:`optuna.storages.BaseStorage`).

    Args:
        storage: the Optuna storage.
        name: the study it guards (the lock is the study ``f"{name}:lock"``).
        lease: seconds after which a lock whose holder cannot be checked (another host, or
            killed before it wrote its name) counts as abandoned.
        wait: the most seconds :meth:`acquire` waits (None: forever).

    ``with StorageLock(storage, "robot"): ...`` holds it for the block.
    """

    def __init__(self, storage, name: str, *, lease: float = 30.0, wait: float | None = None) -> None:
        self.storage, self.name, self.lease, self.wait = storage, f"{name}:lock", float(lease), wait
        self._study_id: int | None = None
        self._token: str | None = None
        self._since = 0.0  # when this process took it (monotonic)
        self._seen: tuple[int, str | None, float] | None = None  # (study id, token, first seen)

    def acquire(self) -> None:
        """Hold the lock, waiting (polls of 2 to 50 ms) while another process holds it."""
        from optuna.exceptions import DuplicatedStudyError
        from optuna.study import StudyDirection

        start, pause = time.monotonic(), 0.002
        while True:
            try:
                sid = self.storage.create_new_study([StudyDirection.MINIMIZE], self.name)
            except DuplicatedStudyError:
                self._break_if_abandoned()
            else:
                token = uuid.uuid4().hex
                try:
                    self.storage.set_study_user_attr(sid, "holder", {"host": HOST, "pid": os.getpid(), "token": token})
                except KeyError:  # broken as abandoned before its holder was written (the storage was away): again
                    continue
                self._study_id, self._token, self._since = sid, token, time.monotonic()
                return
            self._wait_while_held(pause)
            if self.wait is not None and time.monotonic() - start > self.wait:
                raise LockTimeout(f"the study lock {self.name!r} stayed held for {self.wait:g} s; another process "
                                  "is updating the study, or one was cut off from the storage: try again")
            pause = min(0.05, pause * 1.5)

    def _wait_while_held(self, pause: float) -> None:
        """Sleep ``pause``, then look (reads only, which never hold up the holder's writes)
        until the lock is free, for at most a second."""
        end, pause = time.monotonic() + 1.0, max(pause, 0.005)
        time.sleep(pause)
        while time.monotonic() < end:
            try:
                self.storage.get_study_id_from_name(self.name)
            except KeyError:
                return
            time.sleep(pause)
            pause = min(0.05, pause * 1.3)

    def _break_if_abandoned(self) -> None:
        """Delete the lock if its holder is gone (see the module's docstring)."""
        try:
            sid = self.storage.get_study_id_from_name(self.name)
            holder = self.storage.get_study_user_attrs(sid).get("holder")
        except KeyError:  # released meanwhile
            return
        token = None if holder is None else holder.get("token")
        if holder is not None and holder.get("host") == HOST:  # a process here: abandoned only if gone
            abandoned = not _pid_alive(int(holder.get("pid", 0)))
        else:
            if self._seen is None or self._seen[:2] != (sid, token):
                self._seen = (sid, token, time.monotonic())
            abandoned = time.monotonic() - self._seen[2] > self.lease
        if not abandoned:
            return
        try:  # the same lock still (a study id can be reused once deleted): its token
            now = self.storage.get_study_user_attrs(self.storage.get_study_id_from_name(self.name)).get("holder")
            if (None if now is None else now.get("token")) == token:
                self.storage.delete_study(sid)
        except KeyError:
            pass
        self._seen = None

    def release(self) -> None:
        """Give the lock up (nothing if another process broke it as abandoned)."""
        sid, self._study_id = self._study_id, None
        if sid is None:
            return
        try:
            # held past the lease, it may have been broken and taken under a reused id: still ours?
            if time.monotonic() - self._since < 0.5 * self.lease or \
                    self.storage.get_study_user_attrs(sid).get("holder", {}).get("token") == self._token:
                self.storage.delete_study(sid)
        except KeyError:
            pass

    def __enter__(self) -> StorageLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
