"""Files a run writes: atomic writes (an interrupted run keeps the last complete file) and
the run's checkpoint."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["atomic_save", "atomic_write_json", "load_checkpoint"]


def _publish(tmp: str, path: Path) -> None:
    """Give the temp file the mode a plain ``open`` would (mkstemp makes it 0600), move it."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def atomic_save(write: Callable[[str], None], path: Path) -> None:
    """Call ``write(tmp_path)`` (e.g. ``fig.savefig``) and move the file into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write JSON so that an interrupted run leaves the previous complete file."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1)
            f.flush()
            os.fsync(f.fileno())

    atomic_save(write, path)


def load_checkpoint(out: Path) -> dict:
    """The checkpoint of the run in ``out`` (``checkpoint.pt``), for ``--resume``."""
    import torch

    path = Path(out) / "checkpoint.pt"
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint to resume in {out} (expected {path})")
    return torch.load(path, weights_only=False)
