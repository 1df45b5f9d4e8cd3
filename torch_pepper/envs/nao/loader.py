"""pybullet, imported when a simulator is built and never with its "pybullet build time" banner."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

__all__ = ["import_pybullet"]

pybullet = None  # the module, once import_pybullet() has run


def _flush_c_stdout() -> None:
    with contextlib.suppress(Exception):  # no C library reachable: nothing buffered to flush
        ctypes.CDLL(None).fflush(None)


def import_pybullet():
    """The ``pybullet`` module, imported on first use without its "pybullet build time" banner.

    The banner is printed by the C extension at import (on file descriptor 1 or 2, depending
    on the build), which no ``sys.stdout`` redirection reaches: both descriptors point at
    ``os.devnull`` for the import (C's buffers flushed before they are restored). Every
    process (the parent and each pool worker) imports pybullet through here.
    """
    global pybullet
    if pybullet is None:
        if "pybullet" not in sys.modules:
            with _silenced_fds(1, 2):
                import pybullet  # noqa: F401
        pybullet = sys.modules["pybullet"]
    return pybullet


@contextlib.contextmanager
def _silenced_fds(*fds: int):
    """File descriptors ``fds`` point at ``os.devnull`` inside the block (C-level output too)."""
    sys.stdout.flush()
    sys.stderr.flush()
    _flush_c_stdout()
    saved = {}
    for fd in fds:
        with contextlib.suppress(OSError):  # a closed descriptor prints nothing anyway
            saved[fd] = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in saved:
            os.dup2(devnull, fd)
        yield
    finally:
        _flush_c_stdout()
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)
