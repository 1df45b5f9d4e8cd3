"""PoWER's exploration updates (2.17; Kober & Peters 2011) and power-joint's full covariance."""

from __future__ import annotations

import torch
from torch import Tensor

from .rewards import _total_weight

__all__ = [
    "power_diagonal_update",
    "power_full_update",
    "power_covariance_update",
    "power_joint_update",
    "floor_covariance",
]


def floor_covariance(S: Tensor, floor: float) -> Tensor:
    """``S + f I`` with ``f = max(floor, m eps max_i S_ii)``: a floor that survives rounding.

    ``S``: ``(..., m, m)`` symmetric PSD (a sample covariance; rank-deficient when fewer
    samples than ``m`` carry weight). An absolute ``floor`` alone vanishes once the entries
    of ``S`` are so large that it is below their rounding error (float32 at ``s0 = 1e4``:
    ``1e4 + 1e-6 == 1e4``) and ``S`` turns indefinite. ``m eps max_i S_ii`` (``eps`` the
    dtype's machine epsilon; ``max_i S_ii <= lambda_max``) is the size of that rounding
    error, the scale below which a Cholesky factorisation cannot tell an eigenvalue from 0.
    Where the absolute floor is the larger one (every run with moderate variances), the
    result is bit for bit ``S + floor I``.

    Returns:
        ``(..., m, m)``.

    >>> S = torch.diag(torch.tensor([1e4, 0.0]))
    >>> floor_covariance(S, 1e-6)[1, 1] > 0  # 1e-6 alone would be lost beside 1e4 in float32
    tensor(True)
    >>> floor_covariance(torch.zeros(2, 2), 1e-6)[0, 0].item() == torch.tensor(1e-6).item()
    True
    """
    m = S.shape[-1]
    eye = torch.eye(m, dtype=S.dtype, device=S.device)
    top = torch.diagonal(S, dim1=-2, dim2=-1).amax(-1)[..., None, None]  # (..., 1, 1)
    f = torch.clamp_min(m * torch.finfo(S.dtype).eps * top, floor)
    return S + f * eye


def power_diagonal_update(e: Tensor, R: Tensor, *, floor: float) -> Tensor:
    """``power-diagonal``: ``var_ij' = sum_h R_h e_hij^2 / sum_h R_h`` (the diagonal of 2.17).

    Args:
        e: ``(*B, k, d, p)`` exploration ``Theta_h - M_old`` of the selected rollouts.
        R: ``(*B, k)`` their weights (total returns ``Q_1`` under top-k).
        floor: lower bound on every variance.

    Returns:
        ``(*B, d, p)``.

    >>> power_diagonal_update(torch.ones(2, 1, 1), torch.tensor([1.0, 3.0]), floor=0.0)
    tensor([[1.]])
    """
    total = _total_weight(R)
    return (torch.einsum("...h,...hij->...ij", R, e * e) / total[..., None, None]).clamp_min(floor)


def power_full_update(e: Tensor, R: Tensor, *, floor: float) -> Tensor:
    """``power-full``: ``Sigma_i' = sum_h R_h e_hi e_hi^T / sum_h R_h`` (2.17), per action dim ``i``,
    floored by :func:`floor_covariance` (a rank-deficient sample covariance, ``k < p``, stays
    sampleable).

    Args:
        e: ``(*B, k, d, p)``; R: ``(*B, k)``; floor: the absolute eigenvalue floor.

    Returns:
        ``(*B, d, p, p)``.

    >>> power_full_update(torch.ones(1, 1, 2), torch.ones(1), floor=0.5)
    tensor([[[1.5000, 1.0000],
             [1.0000, 1.5000]]])
    """
    total = _total_weight(R)
    S = torch.einsum("...h,...hia,...hib->...iab", R, e, e) / total[..., None, None, None]
    return floor_covariance(S, floor)


def power_covariance_update(e: Tensor, R: Tensor, *, kind: str, floor: float) -> Tensor:
    """PoWER's exploration update (2.17) by name: ``kind="diagonal"`` is
    :func:`power_diagonal_update` (``(*B, d, p)``), ``"full"`` :func:`power_full_update`
    (``(*B, d, p, p)``); ``e``: ``(*B, k, d, p)``, ``R``: ``(*B, k)``.

    >>> power_covariance_update(torch.ones(1, 1, 1), torch.ones(1), kind="diagonal", floor=0.0)
    tensor([[1.]])
    """
    updates = {"diagonal": power_diagonal_update, "full": power_full_update}
    if kind not in updates:
        raise ValueError(f"unknown PoWER covariance kind {kind!r}; use 'diagonal' or 'full'")
    return updates[kind](e, R, floor=floor)


def power_joint_update(r: Tensor, w: Tensor, Q: Tensor, *, floor: float) -> Tensor:
    """``power-joint``: one full ``d x d`` action covariance ``S' = sum w r r^T / sum Q``.

    PePPER's D-update (3.31) with ``W = 0`` and a full matrix: PePPER without the low-rank
    structure, floored by :func:`floor_covariance` to keep it positive definite.

    Args:
        r: ``(*B, N, d)`` residuals from the new mean; w: ``(*B, N)`` = ``Q / |phi|^2``;
        Q: ``(*B, N)``.

    Returns:
        ``S'``: ``(*B, d, d)``.

    >>> power_joint_update(torch.ones(1, 2), torch.ones(1), torch.ones(1), floor=0.5)
    tensor([[1.5000, 1.0000],
            [1.0000, 1.5000]])
    """
    S = torch.einsum("...n,...ni,...nj->...ij", w, r, r) / _total_weight(Q)[..., None, None]
    return floor_covariance(S, floor)
