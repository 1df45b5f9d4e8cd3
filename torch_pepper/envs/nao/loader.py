"""pybullet, imported when a simulator is built and never with its "pybullet build time" banner."""

from __future__ import annotations

import sys

from ..quiet import silenced_fds

__all__ = ["import_pybullet"]

pybullet = None  # the module, once import_pybullet() has run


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
            with silenced_fds(1, 2):
                import pybullet  # noqa: F401
        pybullet = sys.modules["pybullet"]
    return pybullet
