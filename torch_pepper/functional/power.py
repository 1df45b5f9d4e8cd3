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
    """``S + f I`` with ``f = floor``, raised where the dtype needs it: a floor that survives rounding.

    ``S``: ``(..., m, m)`` symmetric PSD (a sample covariance; rank-deficient when fewer
    samples than ``m`` carry weight). An absolute ``floor`` alone vanishes once the entries
    of ``S`` are so large that it is below their rounding error (float32 at ``s0 = 1e4``:
    ``1e4 + 1e-6 == 1e4``), and ``S + floor I`` is then not positive definite in the dtype.
    For exactly those matrices (a Cholesky factorisation of ``S + floor I`` fails) ``f`` is
    raised to ``m eps trace(S)`` (``eps`` the dtype's machine epsilon: the scale of that
    rounding error) and doubled until the factorisation succeeds. Every other matrix -- all
    of them in a run with moderate variances -- gets bit for bit ``S + floor I``.

    Returns:
        ``(..., m, m)``.

    >>> S = torch.full((2, 2), 1e4)  # rank 1
    >>> bool(torch.linalg.cholesky_ex(S + 1e-6 * torch.eye(2)).info == 0)  # 1e-6 is lost
    False
    >>> bool(torch.linalg.cholesky_ex(floor_covariance(S, 1e-6)).info == 0)
    True
    >>> torch.equal(floor_covariance(S * 1e-8, 1e-6), S * 1e-8 + 1e-6 * torch.eye(2))  # enough
    True
    """
    m = S.shape[-1]
    eye = torch.eye(m, dtype=S.dtype, device=S.device)
    f = torch.full(S.shape[:-2], floor, dtype=S.dtype, device=S.device)
    out = S + f[..., None, None] * eye
    bad = torch.linalg.cholesky_ex(out).info != 0  # (...,)
    if not bad.any():
        return out
    scale = m * torch.finfo(S.dtype).eps * torch.diagonal(S, dim1=-2, dim2=-1).abs().sum(-1)
    f = torch.where(bad, torch.maximum(f, scale), f)
    for _ in range(64):  # doublings: far more than any finite S needs
        out = S + f[..., None, None] * eye
        bad = torch.linalg.cholesky_ex(out).info != 0
        if not bad.any():
            break
        f = torch.where(bad, 2 * f, f)
    return out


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
