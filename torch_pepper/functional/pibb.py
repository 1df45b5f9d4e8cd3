"""PI^BB (Stulp & Sigaud 2012, "Policy Improvement Methods: Between Black-Box Optimization
and Episodic Reinforcement Learning", Sec. 3.3): reward-weighted averaging of the rollouts'
parameters with exponentiated, range-normalised costs, and covariance adaptation from the
same weights. No maintained library implements it, hence these two functions.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["pibb_weights", "pibb_update"]


def pibb_weights(returns: Tensor, eliteness: float = 10.0) -> Tensor:
    """The probabilities ``P_k = exp(-h (J_k - min J) / (max J - min J)) / sum`` of the ``H``
    rollouts, ``J = -return`` the cost, ``h`` the eliteness (the paper's 10).

    Equal costs give equal weights. Args: ``returns`` ``(*B, H)``. Returns ``(*B, H)``.

    >>> pibb_weights(torch.tensor([0.0, 1.0]), eliteness=1.0)
    tensor([0.2689, 0.7311])
    """
    J = -returns
    lo, hi = J.amin(-1, keepdim=True), J.amax(-1, keepdim=True)
    span = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    return torch.softmax(-eliteness * (J - lo) / span, dim=-1)  # exp(-h s_k) / sum, stably


def pibb_update(theta: Tensor, weights: Tensor, mean: Tensor, floor: float) -> tuple[Tensor, Tensor]:
    """The new mean ``sum_k P_k theta_k`` and the diagonal covariance
    ``sum_k P_k (theta_k - mean)^2`` around the mean the rollouts were drawn from (the
    paper's covariance matrix adaptation, diagonal since ``H << d p``), floored at ``floor``.

    Args:
        theta: ``(*B, H, d, p)``; weights: ``(*B, H)``, summing to 1; mean: ``(*B, d, p)``.

    Returns:
        ``(*B, d, p)`` mean and variance.
    """
    w = weights.to(theta.dtype)[..., None, None]  # (*B, H, 1, 1)
    new_mean = (w * theta).sum(-3)
    var = (w * (theta - mean.unsqueeze(-3)) ** 2).sum(-3)
    return new_mean, var.clamp_min(floor)
