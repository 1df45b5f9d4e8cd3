"""Episode-based REPS weights: the temperature from the dual of ``KL <= epsilon`` (beyond the thesis)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "reps_kl",
    "reps_temperature",
    "reps_weights",
]


def reps_kl(R: Tensor, eta: Tensor, mask: Tensor | None = None) -> Tensor:
    """``KL(p || uniform)`` of the REPS weights ``p_h ∝ exp(R_h / eta)`` over the last dim
    (over the samples where ``mask`` is True, if given)."""
    logits = R / eta.unsqueeze(-1)
    if mask is None:
        logp = torch.log_softmax(logits, dim=-1)
        return (logp.exp() * (logp + math.log(R.shape[-1]))).sum(-1)
    logp = torch.log_softmax(logits.masked_fill(~mask, float("-inf")), dim=-1)
    count = mask.sum(-1, keepdim=True).to(R.dtype)
    terms = logp.exp() * (logp + count.log())
    return torch.where(mask, terms, torch.zeros_like(terms)).sum(-1)


def reps_temperature(R: Tensor, epsilon: float, iterations: int = 80, mask: Tensor | None = None) -> Tensor:
    """Episode-based REPS temperature ``eta`` for returns ``R`` (``(*B, H)``) -> ``(*B,)``.

    The new sample distribution ``p_h ∝ exp(R_h / eta)`` with the largest expected return
    whose KL divergence from the old one (uniform over the ``H`` samples) is ``epsilon``:
    ``eta`` minimises the dual ``g(eta) = eta epsilon + eta log mean_h exp(R_h / eta)``, whose
    stationarity condition is ``KL(p || uniform) = epsilon``. The KL falls monotonically from
    ``log H`` (eta -> 0) to 0 (eta -> inf), so it is solved by bisection on ``log eta``
    (batched; the dual is 1-d and convex, so a bracketing solve is exact and cheap). For
    ``epsilon >= log H`` the greedy limit (the tiniest eta bracketed) is returned.
    ``mask`` (bool, like ``R``): only these samples take part (each row needs one).

    >>> R = torch.tensor([0.0, 1.0, 2.0, 3.0])
    >>> eta = reps_temperature(R, 0.5)
    >>> round(float(reps_kl(R, eta)), 4)
    0.5
    """
    if not epsilon > 0:
        raise ValueError(f"the REPS KL bound epsilon must be > 0, got {epsilon}")
    valid = torch.ones_like(R, dtype=torch.bool) if mask is None else mask
    if not torch.isfinite(torch.where(valid, R, torch.zeros_like(R))).all():
        raise ValueError("returns contain NaN or infinite values: the rollout data is broken")
    if not valid.any(-1).all():
        raise ValueError("REPS needs at least one valid sample in every row of the mask")
    hi_R = torch.where(valid, R, torch.full_like(R, float("-inf"))).amax(-1)
    lo_R = torch.where(valid, R, torch.full_like(R, float("inf"))).amin(-1)
    spread = (hi_R - lo_R).clamp_min(torch.finfo(R.dtype).eps)  # (*B,)
    lo, hi = torch.log(spread * 1e-6), torch.log(spread * 1e6)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        too_greedy = reps_kl(R, mid.exp(), mask) > epsilon  # KL too large: eta must grow
        new_lo, new_hi = torch.where(too_greedy, mid, lo), torch.where(too_greedy, hi, mid)
        if torch.equal(new_lo, lo) and torch.equal(new_hi, hi):
            break  # the bracket is down to adjacent floats: later steps would change nothing
        lo, hi = new_lo, new_hi
    return torch.exp(0.5 * (lo + hi))


def reps_weights(R: Tensor, epsilon: float, mask: Tensor | None = None) -> Tensor:
    """REPS sample weights ``exp((R - max R) / eta)`` (``(*B, H)``, max 1; 0 where ``mask``
    is False), see :func:`reps_temperature`."""
    eta = reps_temperature(R, epsilon, mask=mask)
    if mask is None:
        return torch.exp((R - R.amax(-1, keepdim=True)) / eta.unsqueeze(-1))
    top = torch.where(mask, R, torch.full_like(R, float("-inf"))).amax(-1, keepdim=True)
    w = torch.exp((torch.where(mask, R, top) - top) / eta.unsqueeze(-1))
    return torch.where(mask, w, torch.zeros_like(w))
