"""Files a run writes: atomic writes (an interrupted run keeps the last complete file), the
run's checkpoint, and the ``results.json`` of a finished or a broken run."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["TEMP_MARK", "atomic_save", "atomic_write_json", "holds_finished_run", "load_checkpoint",
           "remove_temporaries", "save_broken_run"]

#: Marks the name of a file being written by :func:`atomic_save`: ``<stem>.tmp-XXXXXXXX<suffix>``
#: (the suffix kept, for writers that choose the format by it). A killed run leaves it behind.
TEMP_MARK = ".tmp-"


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


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write JSON so that an interrupted run leaves the previous complete file."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1)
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
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:200]
        raise ValueError(
            f"{path} is truncated or not a checkpoint ({reason}), so {out} holds no usable checkpoint: "
            "start a new run"
        ) from exc
    if not (isinstance(state, dict) and isinstance(state.get("config"), dict)):
        raise ValueError(f"{path} is not a run's checkpoint, so {out} cannot be resumed: start a new run")
    return state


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
