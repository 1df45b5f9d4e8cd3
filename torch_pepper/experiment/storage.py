"""Files a run writes: atomic writes (an interrupted run keeps the last complete file), the
run's checkpoint, the ``results.json`` of a finished or a broken run, and the lock of a
folder a run is writing in."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = ["LOCK_NAME", "TEMP_MARK", "FolderInUseError", "Throttle", "atomic_save", "atomic_write_json",
           "holds_finished_run", "load_checkpoint", "load_part", "locked_folder", "part_path", "remove_parts",
           "remove_temporaries", "save_broken_run"]

#: Marks the name of a file being written by :func:`atomic_save`: ``<stem>.tmp-XXXXXXXX<suffix>``
#: (the suffix kept, for writers that choose the format by it). A killed run leaves it behind.
TEMP_MARK = ".tmp-"

#: The lock file of a folder a run is writing in (:func:`locked_folder`): the run's pid.
LOCK_NAME = "run.lock"


class FolderInUseError(RuntimeError):
    """Another live process holds the folder's lock (:func:`locked_folder`)."""


def _holder(lock: Path) -> int | None:
    """The pid in ``lock``; None if there is no lock, 0 if it holds no pid."""
    try:
        text = lock.read_text().strip()
    except FileNotFoundError:
        return None
    return int(text) if text.isdigit() else 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@contextlib.contextmanager
def locked_folder(folder: Path) -> Iterator[None]:
    """Hold ``folder/run.lock`` (:data:`LOCK_NAME`, this process's pid, created atomically)
    while the block runs, and remove it at the end, also on an exception. The folder is made
    if missing, and removed again (with the parents made for it) if the block left it empty,
    e.g. a run that failed before writing anything. Within a block of the same process it does
    nothing (an outer block holds it).

    A lock left by a process that is no longer alive (a killed run) is taken over, with a
    ``RuntimeWarning``.

    Raises:
        FolderInUseError: a live process holds the lock (its pid in the message).

    >>> with tempfile.TemporaryDirectory() as scratch:
    ...     folder = Path(scratch) / "run"
    ...     with locked_folder(folder):
    ...         held = (folder / LOCK_NAME).read_text() == f"{os.getpid()}\\n"
    ...     print(held, folder.exists())  # the folder it made, left empty: removed
    True False
    """
    lock = Path(folder) / LOCK_NAME
    me = os.getpid()
    if _holder(lock) == me:
        yield
        return
    made = [p for p in (lock.parent, *lock.parent.parents) if not p.exists()]  # innermost first
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            pid = _holder(lock)
            if pid is None:  # removed meanwhile: try again
                continue
            if pid and _alive(pid):
                raise FolderInUseError(
                    f"{folder} is in use by the run of process {pid} (its lock {lock}): wait for that run to "
                    f"end or choose another output folder; if no such run is going, delete {lock}"
                ) from None
            left = f"process {pid}, which is no longer running" if pid else "a run that wrote no pid into it"
            warnings.warn(f"{lock} was left by {left}: this run takes it over", RuntimeWarning, stacklevel=3)
            lock.unlink(missing_ok=True)
    with os.fdopen(fd, "w") as f:
        f.write(f"{me}\n")
    try:
        yield
    finally:
        if _holder(lock) == me:
            lock.unlink()
        for empty in made:
            try:
                empty.rmdir()
            except OSError:  # not empty: the run's files
                break


def _publish(tmp: str, path: Path) -> None:
    """Give the temp file the mode a plain ``open`` would (mkstemp makes it 0600), move it."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def atomic_save(write: Callable[[str], None], path: Path) -> None:
    """Call ``write(tmp_path)`` (e.g. ``fig.savefig``) and move the file into place.

    The temporary file lies beside ``path``, named with :data:`TEMP_MARK`; an exception
    removes it, a killed process leaves it for :func:`remove_temporaries`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem + TEMP_MARK, suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_temporaries(folder: Path) -> list[Path]:
    """Delete the temporary files that interrupted :func:`atomic_save` calls left directly in
    ``folder`` (a killed run's half-written checkpoint, results or figures); returns them."""
    left = sorted(p for p in Path(folder).glob(f"*{TEMP_MARK}*") if p.is_file())
    for p in left:
        p.unlink()
    return left


def _finite_or_null(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, infinity) as None, in its dicts, lists and tuples."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    return obj


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as strict JSON (a non-finite number, e.g. the NaN return of a run that
    failed on NaN rewards, as ``null``) so that an interrupted run leaves the previous
    complete file."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(_finite_or_null(obj), f, indent=1, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())

    atomic_save(write, path)


def load_checkpoint(out: Path) -> dict:
    """The checkpoint of the run in ``out`` (``checkpoint.pt``), to resume it.

    Raises:
        FileNotFoundError: ``out`` is missing, or holds no ``checkpoint.pt`` (a run killed
            before its first checkpoint, or a folder that is not a run's).
        ValueError: ``checkpoint.pt`` is empty, truncated or not a checkpoint.
        Either way the message says that the run cannot be resumed and a new run must be
        started.
    """
    import torch

    out = Path(out)
    path = out / "checkpoint.pt"
    if not out.is_dir():
        raise FileNotFoundError(f"there is no run folder {out} to resume: start a new run")
    if not path.is_file():
        raise FileNotFoundError(
            f"{out} holds no checkpoint ({path.name}; the run stopped before its first one, or the "
            "folder is not a run's): nothing to resume, start a new run"
        )
    if path.stat().st_size == 0:
        raise ValueError(f"{path} is empty, so {out} holds no usable checkpoint: start a new run")
    try:
        state = torch.load(path, weights_only=False)
    except Exception as exc:  # a truncated or foreign file fails in many ways (EOFError, UnpicklingError, ...)
        raise ValueError(
            f"{path} is truncated or not a checkpoint ({_reason(exc)}), so {out} holds no usable checkpoint: "
            "start a new run"
        ) from exc
    if not (isinstance(state, dict) and isinstance(state.get("config"), dict)):
        raise ValueError(f"{path} is not a run's checkpoint, so {out} cannot be resumed: start a new run")
    return state


class Throttle:
    """Calls ``write(payload)`` at most every ``every`` seconds, and spends at most ~10 % of
    the time in it (``every=0``: always); ``force`` writes regardless."""

    def __init__(self, every: float, write: Callable[[Any], None]) -> None:
        self.every, self.write = every, write
        self.last, self.cost = time.monotonic(), 0.0

    def __call__(self, payload: Any, force: bool = False) -> None:
        wait = self.every and max(self.every, 10 * self.cost)
        if not force and time.monotonic() - self.last < wait:
            return
        t0 = time.monotonic()
        self.write(payload)
        self.last = time.monotonic()
        self.cost = self.last - t0


def part_path(out: Path, algo: str, trials: tuple[int, int] | None = None) -> Path:
    """Where a worker checkpoints ``algo`` (its ``trials`` range ``lo..hi-1``) while it runs:
    ``out/checkpoint.<algo>.pt`` or ``out/checkpoint.<algo>.<lo>-<hi>.pt``."""
    tail = "" if trials is None else f".{trials[0]}-{trials[1]}"
    return Path(out) / f"checkpoint.{algo}{tail}.pt"


def remove_parts(out: Path, algo: str) -> None:
    """Remove every worker checkpoint of ``algo`` in ``out``."""
    for path in [part_path(out, algo), *Path(out).glob(f"checkpoint.{algo}.*-*.pt")]:
        path.unlink(missing_ok=True)


def load_part(path: Path) -> dict | None:
    """A worker's checkpoint of its unit (``checkpoint.<algo>[.<lo>-<hi>].pt``), None if there
    is none. One that cannot be read (truncated, e.g. by a kill) is deleted, with a
    ``RuntimeWarning``: its unit (an algorithm, or a range of its trials) then runs again
    from the start."""
    import torch

    path = Path(path)
    if not path.is_file():
        return None
    try:
        return torch.load(path, weights_only=False)
    except Exception as exc:  # as in load_checkpoint: EOFError, RuntimeError of the zip reader, ...
        path.unlink()
        warnings.warn(f"{path} is truncated or not a checkpoint ({_reason(exc)}): it is discarded and "
                      "the algorithm or trials it held run again from the start", RuntimeWarning, stacklevel=2)
        return None


def _reason(exc: BaseException) -> str:
    """An exception as one short line."""
    return " ".join(f"{type(exc).__name__}: {exc}".split())[:200]


def holds_finished_run(path: Path) -> bool:
    """Whether ``path`` is a ``results.json`` of a run that ended without an error."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(record, dict) and isinstance(record.get("algorithms"), dict) and "error" not in record


def save_broken_run(out: Path, results: dict, current: dict | None, exc: Exception) -> None:
    """``results.json`` of a run that stopped on an error: the finished algorithms, the
    running one's iterations so far (``"partial": true``), and ``"error"``."""
    broken = dict(results, algorithms=dict(results["algorithms"]), error=f"{type(exc).__name__}: {exc}")
    if current is not None:
        broken["algorithms"][current["algo"]] = dict(
            current["history"], final=current["final"], partial=True, iterations_done=current["iteration"]
        )
    atomic_write_json(out / "results.json", broken)
