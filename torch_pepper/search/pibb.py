"""PI^BB (Stulp & Sigaud 2012) in ask/tell form: :class:`PIBBSearch`."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from ..functional import pibb_update, pibb_weights
from .base import SearchSettings
from .gaussian import GaussianSearch, check_eliteness

__all__ = ["PIBBOptions", "PIBBSearch", "build_pibb"]


class PIBBSearch(GaussianSearch):
    """PI^BB: ``H`` rollouts ``Theta_k ~ N(M, diag(var))``, weighted by
    :func:`~torch_pepper.functional.pibb_weights` of their returns (eliteness ``h``), the
    mean their weighted average and the variance their weighted spread around the old mean
    (:func:`~torch_pepper.functional.pibb_update`), ``*B`` learners at once. Every rollout
    is weighted (PI^BB has no elites).

    Args:
        mean0: ``(*B, d, p)``. init_variance: ``s0`` per parameter. rollouts: ``H``.
        eliteness: ``h``, the paper's 10. variance_floor: lower bound of the variances.
        seed: of the generator that draws the exploration.

    Attributes:
        var: ``(*B, d, p)``, each parameter's exploration variance.
    """

    label = "PI^BB"
    state_fields = ("var",)

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, eliteness: float = 10.0,
                 variance_floor: float = 1e-6, seed: int = 0) -> None:
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, seed=seed)
        self.eliteness, self.floor = check_eliteness(eliteness), float(variance_floor)
        self.var = torch.full_like(mean0, float(init_variance))

    def _sample(self) -> tuple[Tensor, Tensor]:
        theta = self._mean.unsqueeze(-3) + self.var.sqrt().unsqueeze(-3) * self.draw()
        return theta, theta

    def _update(self, td: TensorDictBase, theta: Tensor) -> None:
        weights = pibb_weights(self.returns(td), self.eliteness)
        self._mean, self.var = pibb_update(theta, weights, self._mean, self.floor)


@dataclass(frozen=True)
class PIBBOptions:
    """PI^BB's option: ``variance_floor``, the lower bound of its variances."""

    variance_floor: float = 1e-6


def build_pibb(s: SearchSettings, o: PIBBOptions) -> PIBBSearch:
    """PI^BB with its paper's eliteness h = 10 over all rollouts (``elites`` does not apply)."""
    return PIBBSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts,
                      variance_floor=o.variance_floor, seed=s.seed)
