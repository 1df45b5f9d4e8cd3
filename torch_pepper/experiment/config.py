"""The shared settings of one run (:class:`RunConfig`), checked when made; the runner
(:mod:`torch_pepper.experiment.run`) and the command line build their runs from it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from ..names import ALGORITHMS, PAIRED, missing_extra
from ..search.base import check_elites, check_initial_variance

__all__ = ["RunConfig"]


def _whole(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"RunConfig.{name} must be a whole number >= {low}, got {value!r}")


def _number(name: str, value, *, positive: bool) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (value <= 0 if positive else value < 0):
        raise ValueError(f"RunConfig.{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")


@dataclass
class RunConfig:
    """The shared settings of one run (the command line's options), checked when made and
    again when a run starts (:meth:`check`).

    ``elites=None``: each algorithm's own default (see :func:`~torch_pepper.search.make_search`).
    ``latent_dim=None`` / ``init_variance=None``: the task's default, for tasks that derive
    them from the env (:func:`torch_pepper.train` does, before the run starts).
    ``latent_dim``, ``variance_floor``, ``estep``, ``weighting``, ``temperature`` and ``space``
    are the algorithms' options (:meth:`search_options`): each algorithm takes those it
    declares, and its own code checks them.
    """

    algos: Sequence[str]
    trials: int
    iterations: int
    rollouts: int
    elites: int | None
    latent_dim: int | str | None
    init_variance: float | None
    seed: int = 0
    device: str = "cpu"
    variance_floor: float = 1e-6
    estep: str = "new-mean"
    weighting: str = "topk"
    temperature: float | None = None
    space: str = "action"
    checkpoint_every: float = 2.0  # seconds between checkpoints; 0 = after every iteration
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.check()

    def search_options(self) -> dict:
        """The options every algorithm of the run is offered (each takes those it declares)."""
        return dict(latent_dim=self.latent_dim, variance_floor=self.variance_floor, estep=self.estep,
                    weighting=self.weighting, temperature=self.temperature, space=self.space)

    def check(self) -> None:
        """Raise a ``ValueError`` naming the first setting that makes no sense."""
        algos = list(self.algos)
        if not algos:
            raise ValueError(f"RunConfig.algos is empty: name at least one of {', '.join(ALGORITHMS)}")
        unknown = [a for a in algos if a not in ALGORITHMS]
        if unknown:
            raise ValueError(f"RunConfig.algos: unknown algorithm(s) {unknown}; choose from {', '.join(ALGORITHMS)}")
        if len(set(algos)) < len(algos):
            raise ValueError(f"RunConfig.algos names an algorithm twice: {algos}")
        missing = missing_extra(algos)  # e.g. resuming a run of snes where evotorch is not installed
        if missing:
            raise ValueError(missing)
        _whole("trials", self.trials, 1)
        _whole("iterations", self.iterations, 0)
        _whole("rollouts", self.rollouts, 1)
        paired = [a for a in algos if a in PAIRED]
        if paired and self.rollouts % 2:
            raise ValueError(f"{', '.join(paired)} draw{'s' if len(paired) == 1 else ''} antithetic pairs of rollouts: "
                             f"give an even number of rollouts, not {self.rollouts}")
        check_elites(self.elites, self.rollouts, "RunConfig.")
        if self.latent_dim not in ("auto", None):
            _whole("latent_dim", self.latent_dim, 1)
        if self.init_variance is not None:
            check_initial_variance("RunConfig.init_variance", self.init_variance)
        # a floor of 0 lets a variance collapse to exactly 0, and the next update then fails
        _number("variance_floor", self.variance_floor, positive=True)
        _number("checkpoint_every", self.checkpoint_every, positive=False)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"RunConfig.seed must be a whole number, got {self.seed!r}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"RunConfig.device {self.device!r} is not a torch device (e.g. 'cpu', 'cuda:0')") from exc
