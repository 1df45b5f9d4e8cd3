"""Cumulative step-size adaptation (CSA) for PePPER's exploration (beyond the thesis).

CMA-ES's rule (Hansen 2016, "The CMA Evolution Strategy: A Tutorial", Sec. 4.2): accumulate
the whitened mean steps in an evolution path; a path longer than under random selection
means the steps go the same way (explore wider), a shorter one that they cancel (narrower).
The rule needs the distribution of the mean step under random selection, its *null*:

PePPER's mean update (3.16) is not a weighted average of the rollouts' ``Theta``; it is the
weighted least-squares fit ``M' = A B^-1``. But every action is ``a_t = Theta_h phi_t``, so
``A = sum_h Theta_h B_h`` with ``B_h = sum_t w_ht phi_t phi_t^T`` (rollout ``h``'s share of
``B``), and ``M' - M = sum_h E_h B_h B^-1``. With the exploration ``E_h`` (columns i.i.d.
``N(0, S)``, ``S = W W^T + D``) independent of the weights, ``vec(M' - M) ~ N(0, V (x) S)``,
``V = B^-1 (sum_h B_h B_h) B^-1`` (:func:`mean_step_null`), so
``Z = S^-1/2 (M' - M) V^-1/2`` has i.i.d. standard normal entries (:func:`whitened_mean_step`).
For a weighted average (PoWER-style episode weights with shared features) ``V`` is
``sum_h q_h^2 / (sum_h q_h)^2 I``, CMA's ``1 / mu_eff``. In parameter space the samples are
the columns of ``Theta`` and the same formula holds.

Mirrored rollouts (``Theta = M +- X_i``, one draw for two rollouts: the mean step's share of
the exploration then cancels wherever both rollouts of a pair weigh the same) move the mean
by ``sum_i X_i G_i B^-1`` with ``G_i = B_h - B_h'``, so ``V = B^-1 (sum_i G_i G_i) B^-1``
(:func:`mirrored_pairing`, :func:`mirrored_mean_step_null`). Where both rollouts of every
pair weigh the same, ``V`` vanishes and so does the step: that direction is uninformative,
and :func:`whitened_mean_step` draws its entries from the null.

The path and the factor (:func:`csa_step`), in ``m = d p`` dimensions with ``mu_eff`` the
rollouts' effective number: ``c = (mu_eff + 2) / (m + mu_eff + 5)``,
``damping = 1 + 2 max(0, sqrt((mu_eff - 1) / (m + 1)) - 1) + c``,
``path' = (1 - c) path + sqrt(c (2 - c)) Z``, and the exploration's standard deviation is
multiplied by ``exp(c / damping (|path'| / E|N(0, I_m)| - 1))``, i.e. ``W`` by that factor
and ``D`` by its square. PePPER's EM keeps setting the exploration's shape and its own
scale; CSA multiplies the scale. In many dimensions (the arm: ``m = 494``) ``c`` is small
and EM dominates; in few (Bukin ``m = 2``, a pendulum's gains) CSA reacts within a few
iterations, against EM's shrinking after concentrated weights.

Shapes: ``d`` action dims, ``p`` features, ``n`` latent dims, ``k`` kept rollouts, ``N``
samples (``k`` rollouts' steps, or their ``Theta`` columns, flattened rollout by rollout).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .pepper import feature_weights

__all__ = ["symmetric_power", "mean_step_null", "mirrored_mean_step_null", "mirrored_pairing", "whitened_mean_step",
           "csa_constants", "csa_step"]

#: Eigenvalues below this share of the largest are raised to it in :func:`symmetric_power`:
#: a direction the null barely moves in (collinear features) is not amplified without bound.
RELATIVE_EIGENVALUE_FLOOR = 1e-8


def symmetric_power(X: Tensor, power: float) -> Tensor:
    """``X^power`` of symmetric PSD ``X: (*B, m, m)`` through its eigendecomposition, in float64,
    eigenvalues floored at :data:`RELATIVE_EIGENVALUE_FLOOR` times the largest.

    >>> symmetric_power(torch.tensor([[4.0, 0.0], [0.0, 9.0]]), -0.5)
    tensor([[0.5000, 0.0000],
            [0.0000, 0.3333]], dtype=torch.float64)
    """
    X = X.double()
    lam, V = torch.linalg.eigh(0.5 * (X + X.transpose(-1, -2)))
    lam = lam.clamp_min(RELATIVE_EIGENVALUE_FLOOR * lam.amax(-1, keepdim=True).clamp_min(torch.finfo(X.dtype).tiny))
    return (V * lam.pow(power).unsqueeze(-2)) @ V.transpose(-1, -2)


def _rollout_shares(phi: Tensor, Q: Tensor, rollouts: int) -> tuple[Tensor, Tensor]:
    """``B_h`` ``(*B, k, p, p)`` and ``B^-1`` ``(*B, p, p)``, float64."""
    w, _ = feature_weights(Q, phi)
    phi, w = phi.double(), w.double()
    per = phi.unflatten(-2, (rollouts, -1))  # (*B, k, T, p)
    Bh = per.transpose(-1, -2) @ (w.unflatten(-1, (rollouts, -1)).unsqueeze(-1) * per)  # (*B, k, p, p)
    return Bh, symmetric_power(Bh.sum(-3), -1.0)


def _null(Bh: Tensor, Binv: Tensor, pairing: Tensor | None) -> Tensor:
    G = Bh if pairing is None else torch.einsum("...ih,...hpq->...ipq", pairing.double(), Bh)
    return Binv @ (G @ G).sum(-3) @ Binv


def mean_step_null(phi: Tensor, Q: Tensor, rollouts: int, pairing: Tensor | None = None) -> Tensor:
    """``V = B^-1 (sum_i G_i G_i) B^-1`` ``(*B, p, p)``, float64: the mean step's covariance
    across feature columns under random selection (see the module's text).

    With independent rollouts ``G_h = B_h``. Mirrored ones (``Theta = M +- X_i``) share their
    exploration up to its sign, so a pair moves the mean by ``X_i (B_h - B_h') B^-1``: then
    ``G_i = sum_h pairing[i, h] B_h``.

    Args:
        phi: ``(*B, N, p)``; Q: ``(*B, N)``, ``N = rollouts x`` samples per rollout, grouped by
            rollout (as the losses flatten them).
        pairing: ``(*B, m, rollouts)`` or None (independent rollouts): row ``i`` holds the sign
            (+1, -1; 0 elsewhere) with which each rollout carries the ``i``-th independent draw.
    """
    return _null(*_rollout_shares(phi, Q, rollouts), pairing)


def mirrored_mean_step_null(phi: Tensor, Q: Tensor, rollouts: int, pairing: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`mean_step_null` of mirrored rollouts and, from the same ``B_h``, the largest
    eigenvalue of the independent rollouts' null ``(*B,)``: the ``scale`` that
    :func:`whitened_mean_step` judges the mirrored null's directions by."""
    Bh, Binv = _rollout_shares(phi, Q, rollouts)
    return _null(Bh, Binv, pairing), torch.linalg.eigvalsh(_null(Bh, Binv, None))[..., -1]


def mirrored_pairing(idx: Tensor, drawn: int) -> Tensor:
    """The :func:`mean_step_null` pairing of ``drawn`` rollouts drawn as mirrored pairs: with
    ``m = ceil(drawn / 2)`` draws, rollout ``i < m`` is ``M + X_i`` and rollout ``m + i`` is
    ``M - X_i`` (an odd ``drawn`` leaves the last draw unpaired), of which the kept ones are
    ``idx`` ``(*B, k)`` -> ``(*B, m, k)``.

    >>> mirrored_pairing(torch.tensor([3, 0, 1]), 4).tolist()  # rollouts 1 and 3 are one pair
    [[0.0, 1.0, 0.0], [-1.0, 0.0, 1.0]]
    """
    m = (drawn + 1) // 2
    sign = torch.where(idx >= m, -1.0, 1.0).double()  # (*B, k)
    member = torch.nn.functional.one_hot(torch.where(idx >= m, idx - m, idx), m).transpose(-1, -2).bool()
    return torch.where(member, sign.unsqueeze(-2), torch.zeros((), dtype=torch.float64))  # (*B, m, k)


def whitened_mean_step(dM: Tensor, W: Tensor, D: Tensor, V: Tensor, *, scale: Tensor | None = None,
                       generator: torch.Generator | None = None) -> Tensor:
    """``Z = S^-1/2 dM V^-1/2`` ``(*B, d, p)`` (in ``dM``'s dtype), ``S = W W^T + D``: standard
    normal entries when ``dM`` is a mean step under random selection.

    ``scale=None``: ``V``'s eigenvalues are floored at :data:`RELATIVE_EIGENVALUE_FLOOR` times
    its largest. With ``scale`` ``(*B,)`` (mirrored rollouts, whose null vanishes along a
    direction where both rollouts of every pair weigh the same: there the mean cannot move),
    a direction whose eigenvalue is below that share of ``scale`` tells nothing: its
    entries are drawn from the null itself (``generator``), so that it neither lengthens nor
    shortens the evolution path. The draw is made at every call, so that the generator's
    stream does not depend on the data.

    Args:
        dM: ``(*B, d, p)``; W: ``(*B, d, n)``; D: ``(*B, d)`` or ``(*B, 1)``; V: ``(*B, p, p)``
            from :func:`mean_step_null`; scale: ``(*B,)``, the null's size without mirroring.
    """
    S = W.double() @ W.double().transpose(-1, -2) + torch.diag_embed(D.double().expand(W.shape[:-1]))
    left = symmetric_power(S, -0.5) @ dM.double()
    if scale is None:
        return (left @ symmetric_power(V, -0.5)).to(dM.dtype)
    V = V.double()
    lam, U = torch.linalg.eigh(0.5 * (V + V.transpose(-1, -2)))
    informative = lam > RELATIVE_EIGENVALUE_FLOOR * scale.double().unsqueeze(-1)  # (*B, p)
    Z = left @ U * torch.where(informative, lam, torch.ones_like(lam)).rsqrt().unsqueeze(-2)
    noise = torch.randn(Z.shape, generator=generator, dtype=Z.dtype, device=Z.device)
    Z = torch.where(informative.unsqueeze(-2), Z, noise)
    return (Z @ U.transpose(-1, -2)).to(dM.dtype)


def csa_constants(dims: int, mu_eff: Tensor) -> tuple[Tensor, Tensor]:
    """CMA-ES's default cumulation ``c`` and damping for ``dims`` dimensions and the effective
    number ``mu_eff`` ``(*B,)`` of the weighted rollouts (Hansen 2016, Table 1) -> ``(*B,)`` each.

    >>> c, damping = csa_constants(10, torch.tensor([3.0]))
    >>> round(float(c), 4), round(float(damping), 4)
    (0.2778, 1.2778)
    """
    c = (mu_eff + 2) / (dims + mu_eff + 5)
    damping = 1 + 2 * torch.clamp(torch.sqrt(((mu_eff - 1) / (dims + 1)).clamp_min(0)) - 1, min=0) + c
    return c, damping


def csa_step(path: Tensor, Z: Tensor, mu_eff: Tensor) -> tuple[Tensor, Tensor]:
    """One cumulation of the path and the log-factor of the exploration's standard deviation.

    Args:
        path: ``(*B, d, p)`` (zeros at the start); Z: ``(*B, d, p)`` from
            :func:`whitened_mean_step`; mu_eff: ``(*B,)``.

    Returns:
        the new path ``(*B, d, p)`` and ``log f`` ``(*B,)``: multiply ``W`` by ``f``, ``D`` by ``f^2``.

    >>> path, log_f = csa_step(torch.zeros(1, 4, 1), torch.ones(1, 4, 1), torch.tensor([3.0]))
    >>> round(float(log_f), 4)  # |path| = sqrt(c (2 - c)) 2, below E|N(0, I_4)|: narrower
    -0.0401
    """
    dims = path.shape[-2] * path.shape[-1]
    c, damping = csa_constants(dims, mu_eff.to(path.dtype))
    cb = c[..., None, None]
    path = (1 - cb) * path + torch.sqrt(cb * (2 - cb)) * Z
    chi = math.sqrt(dims) * (1 - 1 / (4 * dims) + 1 / (21 * dims * dims))  # E|N(0, I)|
    return path, (c / damping) * (path.flatten(-2).norm(dim=-1) / chi - 1)
