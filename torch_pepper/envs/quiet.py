"""Silencing what C libraries print straight to the process's file descriptors (pybullet's
build banner, MuJoCo's model-compiler warnings), which no ``sys.stdout`` redirection reaches."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

__all__ = ["silenced_fds"]


def _flush_c_stdout() -> None:
    with contextlib.suppress(Exception):  # no C library reachable: nothing buffered to flush
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def silenced_fds(*fds: int):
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
