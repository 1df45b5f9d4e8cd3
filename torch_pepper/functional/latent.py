"""The automatic latent dimension's column operations (beyond the thesis)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "latent_column_variances",
    "principal_axes",
    "prune_latent_column",
    "grow_latent_column",
]


def latent_column_variances(W: Tensor) -> Tensor:
    """``|w_j|^2``: the exploration variance each column of ``W`` (``(*B, d, n)``) carries, ``(*B, n)``."""
    return (W * W).sum(-2)


def principal_axes(W: Tensor, D: Tensor) -> tuple[Tensor, Tensor]:
    """Rotate the latent space to ``W``'s principal axes: ``W <- W V`` with ``W^T W = V L V^T``,
    strongest column first. The latent prior ``N(0, I)`` is rotation invariant, so ``W W^T``
    and every EM update are unchanged; afterwards the columns are orthogonal and
    ``|w_j|^2`` is the variance of the ``j``-th principal direction (without the rotation
    the same subspace can be spread over many columns). Columns left with less than 1e-12 of
    the trace are set exactly to zero, their variance moved into ``D``.

    Args:
        W: ``(*B, d, n)``; D: ``(*B, d)``.
    """
    _, V = torch.linalg.eigh(W.transpose(-1, -2) @ W)  # ascending
    W = W @ V.flip(-1)
    var = latent_column_variances(W)
    dead = var < 1e-12 * (var.sum(-1, keepdim=True) + D.sum(-1, keepdim=True))
    D = D + (W * W * dead.unsqueeze(-2).to(W.dtype)).sum(-1)
    return torch.where(dead.unsqueeze(-2), torch.zeros_like(W), W), D


def prune_latent_column(W: Tensor, D: Tensor, prune: Tensor) -> tuple[Tensor, Tensor]:
    """Zero the weakest active column of ``W`` where ``prune`` (``(*B,)`` bool) is set and move
    the variance it carried into the diagonal noise: ``D += w_j^2`` (elementwise), so
    ``trace(W W^T + D)`` is unchanged (only ``w_j``'s off-diagonal correlations are dropped).
    A zero column is a fixed point of EM, so it stays inactive until regrown.

    Args:
        W: ``(*B, d, n)``; D: ``(*B, d)`` (diagonal noise); prune: ``(*B,)``.
    """
    var = latent_column_variances(W)
    weakest = torch.where(var > 0, var, torch.full_like(var, float("inf"))).argmin(-1)  # (*B,)
    onehot = torch.nn.functional.one_hot(weakest, W.shape[-1]).to(W.dtype) * prune.unsqueeze(-1).to(W.dtype)
    col = (W * onehot.unsqueeze(-2)).sum(-1)  # (*B, d): the pruned column (0 where not pruning)
    return W * (1.0 - onehot.unsqueeze(-2)), D + col * col


def grow_latent_column(
    W: Tensor, D: Tensor, grow: Tensor, fraction: float, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """Activate one zero column of ``W`` where ``grow`` (``(*B,)``) is set, taking its variance
    from ``D``: ``w_i = +-sqrt(fraction D_i)`` (random signs), ``D_i <- (1 - fraction) D_i``, so
    ``trace(W W^T + D)`` is unchanged. EM then turns the new column towards the rewarded
    directions (or it is pruned again).
    """
    var = latent_column_variances(W)
    free = var == 0
    grow = grow & free.any(-1)
    first = torch.where(free, torch.arange(W.shape[-1], device=W.device), W.shape[-1]).argmin(-1)
    onehot = torch.nn.functional.one_hot(first, W.shape[-1]).to(W.dtype) * grow.unsqueeze(-1).to(W.dtype)
    signs = torch.randint(0, 2, D.shape, generator=generator, device=D.device).to(D.dtype) * 2 - 1
    col = signs * torch.sqrt(fraction * D)  # (*B, d)
    W = W + col.unsqueeze(-1) * onehot.unsqueeze(-2)
    return W, torch.where(grow.unsqueeze(-1), (1.0 - fraction) * D, D)
