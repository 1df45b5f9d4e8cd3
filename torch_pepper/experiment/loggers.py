"""The run's metrics logger: one of torchrl's loggers, or none.

``csv`` needs nothing beyond torchrl; ``tensorboard`` and ``wandb`` need their packages,
installed by the extras ``torch-pepper[tensorboard]`` and ``torch-pepper[wandb]``.
:func:`check_logger` says so before a run starts (without importing them or torch).
"""

from __future__ import annotations

import contextlib
import importlib.util
from pathlib import Path

__all__ = ["LOGGERS", "check_logger", "make_logger"]

#: The logger names, ``"none"`` for no logger.
LOGGERS = ("csv", "tensorboard", "wandb", "none")

#: The package each optional logger needs; its extra has the logger's name.
_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


def check_logger(kind: str) -> None:
    """Raise ``ValueError`` for an unknown logger, ``ModuleNotFoundError`` if its package is
    not installed (the message names the extra to install).

    >>> check_logger("csv")
    >>> check_logger("print")
    Traceback (most recent call last):
    ValueError: unknown logger 'print'; choose from csv, tensorboard, wandb, none
    """
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; choose from {', '.join(LOGGERS)}")
    package = _PACKAGES.get(kind)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ModuleNotFoundError(
            f"the {kind} logger needs the {package} package: install torch-pepper[{kind}]", name=package
        )


def make_logger(kind: str, out: Path, experiment: str):
    """A torchrl logger writing under ``out`` (csv: ``out/<experiment>/scalars/<algo>/*.csv``,
    tensorboard: ``out/<experiment>/events.*``, wandb: a run named ``experiment`` with its
    files in ``out``), or None for ``"none"``.

    torchrl's csv logger makes ``scalars/``, ``videos/`` and ``texts/`` at once; the empty ones
    are removed here (a scalar's file makes its folder when it is logged), so a run that logs
    no video leaves no ``videos/``, and one that fails before its first metric leaves nothing.
    """
    check_logger(kind)
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger

    logger = get_logger(kind, logger_name=str(out), experiment_name=experiment)
    if kind == "csv":
        folder = Path(out) / experiment
        for empty in (folder / "videos", folder / "texts", folder / "scalars", folder):
            with contextlib.suppress(OSError):  # not empty (a resumed run's): kept
                empty.rmdir()
    return logger
