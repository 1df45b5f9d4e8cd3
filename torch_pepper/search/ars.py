"""Augmented Random Search V2-t (Mania, Guy & Recht 2018) in ask/tell form: :class:`ARSSearch`."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor

from ..functional import ars_update
from .base import NoOptions, SearchSettings
from .gaussian import GaussianSearch

__all__ = ["ARSSearch", "DEFAULT_STEP_RATIO", "build_ars"]

#: The default step size ``alpha`` as a multiple of the exploration ``nu``. The paper tunes
#: both per task (``alpha / nu`` from about 0.4 to 2.7 in its MuJoCo settings). ``alpha = nu``
#: does not converge on a 6-parameter quadratic with ``b = 3`` (tests/test_peers.py): there
#: ``sigma_R`` is set by the spread of ``nu^2 |delta|^2`` and the step overshoots, the error
#: staying near a third of the start (seeds 0-9); ``alpha / nu <= 0.25`` reaches 5 % of it in
#: 30 iterations for all ten seeds, 0.3 for nine.
DEFAULT_STEP_RATIO = 0.25


class ARSSearch(GaussianSearch):
    """ARS V2-t (Mania, Guy & Recht 2018, Algorithm 2): ``N = H / 2`` antithetic pairs of
    rollouts ``M + nu delta_j`` and ``M - nu delta_j`` (``delta_j`` standard normal,
    ``d x p``), the mean stepped along the ``b`` best directions by
    :func:`~torch_pepper.functional.ars_update`, ``*B`` learners at once.

    :meth:`ask` returns ``(*B, H, d, p)``: rows ``0..N-1`` are ``M + nu delta_j`` and rows
    ``N..H-1`` the matching ``M - nu delta_j`` (row ``j`` and row ``N + j`` are one pair).

    The exploration ``nu = sqrt(s0)`` stays fixed, as in ARS (there is no covariance to adapt).
    The observation normalisation that makes ARS "V2" is not part of this class: with
    observation features it is the project's
    :class:`~torch_pepper.envs.ObservationFeatures` transform, whose running mean and standard
    deviation (over every learner's observed states, frozen while a batch of rollouts is
    played) are the paper's ``mu_j``, ``Sigma_j``; with time features there is nothing to
    normalise.

    Args:
        mean0: ``(*B, d, p)``. init_variance: ``s0`` per parameter, ``nu = sqrt(s0)``.
        rollouts: ``H``, even. step_size: ``alpha``; default :data:`DEFAULT_STEP_RATIO` ``* nu``
            (the paper tunes ``alpha`` and ``nu`` per task; pass its values here).
        top: ``b``, the directions kept, ``1 <= b <= N``; default ``max(1, N // 2)``.
        seed: of the generator that draws the directions.
    """

    label = "ARS"
    variance_meaning = " (nu = sqrt(s0))"

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, step_size: float | None = None,
                 top: int | None = None, seed: int = 0) -> None:
        if rollouts < 2 or rollouts % 2:
            raise ValueError(f"ars pairs its rollouts: give an even number of rollouts H (>= 2), got {rollouts}")
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, seed=seed)
        self.directions = rollouts // 2
        self.noise = math.sqrt(init_variance)  # nu
        self.step_size = DEFAULT_STEP_RATIO * self.noise if step_size is None else float(step_size)  # alpha
        if not (math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"the ARS step size alpha must be a positive finite number, got {step_size!r}")
        self.top = max(1, self.directions // 2) if top is None else int(top)  # b
        if not 1 <= self.top <= self.directions:
            raise ValueError(f"ARS keeps the top b of its N = H / 2 = {self.directions} directions: "
                             f"b must be between 1 and {self.directions}, got {top}")

    def _sample(self) -> tuple[Tensor, Tensor]:
        """The rollouts and their directions ``delta`` ``(*B, N, d, p)`` (line 4)."""
        delta = self.draw(self.directions)
        m, step = self._mean.unsqueeze(-3), self.noise * delta
        return torch.cat([m + step, m - step], dim=-3), delta  # (*B, H, d, p): N plus rows, then N minus rows

    def _update(self, td: TensorDictBase, delta: Tensor) -> None:
        returns, N = self.returns(td), self.directions
        self._mean = ars_update(self._mean, delta, returns[..., :N], returns[..., N:], top=self.top,
                                step_size=self.step_size)


def build_ars(s: SearchSettings, o: NoOptions) -> ARSSearch:
    """ARS V2-t: ``N = H / 2`` antithetic pairs, exploration ``nu = sqrt(s0)`` (fixed), step
    ``alpha = nu / 4`` (:data:`DEFAULT_STEP_RATIO`), the top ``b = k / 2`` directions (``k``
    elites of ``H`` rollouts: the same share), ``b = N / 2`` without ``elites``."""
    top = None if s.elites is None else max(1, min(s.rollouts // 2, s.elites // 2))
    return ARSSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, top=top, seed=s.seed)
