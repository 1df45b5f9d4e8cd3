"""A step control for PePPER's EM (beyond the thesis): the KL divergence and entropy of its
search distribution through the latent form, and the EM update regularised towards the old
distribution by one scalar per learner, found by a batched 1-d search so that the new
distribution stays within a KL bound of the old one and loses at most a bounded entropy.

The search distribution. A rollout's parameters ``Theta = M + W Z^T + E`` (``d x p``) have
independent columns ``theta_j ~ N(m_j, S)`` with the shared ``S = W W^T + D`` (``D`` diagonal,
``(*B, d)``, or ``(*B, 1)`` isotropic). Everything below is cheap through the latent form:
``log det S = sum log D + log det(I + W^T D^-1 W)`` (the matrix determinant lemma) and
``S^-1 = D^-1 - D^-1 W C W^T D^-1`` with ``C = (I + W^T D^-1 W)^-1`` (Woodbury): ``O(d n^2)``
per learner, never a ``d x d`` inverse.

The regularised update. Add to the weighted samples a pseudo-batch with the same features
whose actions are drawn from the old distribution, holding the share ``alpha`` of the
weight, and take the exact EM update of the enlarged data, in expectation over the
pseudo-batch (:func:`regularised_update`). The mean becomes the convex combination
``(1 - alpha) M' + alpha M_old``, the E-step statistics gain the old distribution's second
moments; ``alpha = 0`` is the plain update (:func:`~torch_pepper.functional.mean_update`,
:func:`~torch_pepper.functional.pepper_w_update`, :func:`~torch_pepper.functional.pepper_noise_update`),
``alpha = 1`` gives back the old ``M, W, D``. This is the EM form of the KL-regularised
M-step of MORE and CREPS (Abdolmaleki et al. 2015; mushroom-rl's ``ConstrainedREPS``): the
weighted likelihood minus ``eta`` times the KL to the old distribution is maximised by the
same mixture of the data's statistics and the old distribution's, with
``alpha = eta / (sum Q + eta)``. Unlike interpolating ``S`` itself, it keeps the low-rank
form PePPER's E-step needs. The least ``alpha`` within the KL bound is found by bisection
(:func:`trust_region_share`), batched over learners like the REPS temperature
(:func:`~torch_pepper.functional.reps_temperature`).

The metric. In action space (3.8) the KL is the weighted mean over the batch's steps of the
KL between the action's distributions, ``G = sum Q u u^T / sum Q`` (:func:`pepper_kl`): the
mean update fits actions, and along the feature directions no step excites it may move far
in ``Theta`` without changing any action. In parameter space the same ``G`` (there
``I / p``) makes it the KL per column of ``Theta``. Either way the bound is in nats per
sample (one action, or one column), for any ``T``, ``p`` or ``d``.

The entropy bound (MORE's second constraint) is kept by a scaling projection: where the
update would lose more than ``gamma`` nats per parameter, ``S`` is scaled up (``W`` by
``sqrt(c)``, ``D`` by ``c``) to lose exactly ``gamma`` (:func:`entropy_projection`; the
entropy projection of Otto et al. 2021, "Differentiable Trust Region Layers"): the learned
shape is kept, only its size cannot collapse faster than ``exp(-gamma)`` in standard
deviation per iteration.

Shapes: ``d`` action dims, ``p`` features, ``n`` latent dims, ``*B`` learners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .pepper import _factor_latent_precision, feature_weights

__all__ = [
    "lowrank_logdet",
    "pepper_entropy",
    "pepper_kl",
    "entropy_projection",
    "EMMoments",
    "em_moments",
    "regularised_update",
    "trust_region_share",
]


def _latent_precision(W: Tensor, D: Tensor) -> tuple[Tensor, Tensor]:
    """``D^-1 W`` ``(*B, d, n)`` and the Cholesky factor of ``I + W^T D^-1 W`` ``(*B, n, n)``."""
    Wd, _, L, info = _factor_latent_precision(W, D)
    if bool((info != 0).any()):  # P >= I exactly: only rounding makes it indefinite
        raise RuntimeError(
            f"I + W^T D^-1 W is not positive definite in {W.dtype} (the exploration's diagonal D, down to "
            f"{float(D.min()):.3g}, is too small against W, up to {float(W.abs().max()):.3g}, for the dtype's "
            "rounding): raise variance_floor, or run the search in float64")
    return Wd, L


def lowrank_logdet(W: Tensor, D: Tensor) -> Tensor:
    """``log det(W W^T + D)`` by the matrix determinant lemma, ``(*B,)``.

    Args:
        W: ``(*B, d, n)``; D: ``(*B, d)`` or ``(*B, 1)`` (isotropic), all ``> 0``.

    >>> W, D = torch.tensor([[1.0], [2.0]]), torch.tensor([1.0, 1.0])
    >>> round(float(lowrank_logdet(W, D)), 4), round(float(torch.logdet(W @ W.T + torch.diag(D))), 4)
    (1.7918, 1.7918)
    """
    d = W.shape[-2]
    _, L = _latent_precision(W, D)
    logD = torch.log(D).sum(-1) * (d if D.shape[-1] == 1 and d > 1 else 1)
    return logD + 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


def pepper_entropy(W: Tensor, D: Tensor, p: int) -> Tensor:
    """Entropy of ``Theta`` (``p`` independent columns ``N(m_j, W W^T + D)``), nats ``(*B,)``."""
    d = W.shape[-2]
    return 0.5 * p * (d * math.log(2 * math.pi * math.e) + lowrank_logdet(W, D))


class _Reference:
    """The old distribution's Woodbury pieces, computed once for many :meth:`kl` calls.

    Args:
        W0: ``(*B, d, n)``; D0: ``(*B, d)`` or ``(*B, 1)``.
    """

    def __init__(self, W0: Tensor, D0: Tensor) -> None:
        self.D = D0.expand(W0.shape[:-1])  # (*B, d)
        self.Wd, self.L = _latent_precision(W0, self.D)
        self.K = torch.cholesky_solve(self.Wd.transpose(-1, -2), self.L)  # C W^T D^-1: (*B, n, d)
        self.diag_inv = 1.0 / self.D - (self.K.transpose(-1, -2) * self.Wd).sum(-1)  # diag(S0^-1)
        self.logdet = torch.log(self.D).sum(-1) + 2.0 * torch.log(torch.diagonal(self.L, dim1=-2, dim2=-1)).sum(-1)

    def solve(self, X: Tensor) -> Tensor:
        """``S0^-1 X`` for ``X: (*B, d, m)`` (Woodbury)."""
        return X / self.D.unsqueeze(-1) - self.Wd @ (self.K @ X)

    def kl(self, delta: Tensor, W1: Tensor, D1: Tensor, G: Tensor | None) -> Tensor:
        """:func:`pepper_kl` with ``delta = M1 - M0``."""
        d, p = delta.shape[-2], delta.shape[-1]
        weight = p if G is None else torch.diagonal(G, dim1=-2, dim2=-1).sum(-1)  # tr(G)
        D1f = D1.expand(W1.shape[:-1])
        trace = (self.solve(W1) * W1).sum((-1, -2)) + (self.diag_inv * D1f).sum(-1)  # tr(S0^-1 S1)
        mahalanobis = (self.solve(delta) * (delta if G is None else delta @ G)).sum((-1, -2))
        return 0.5 * weight * (trace - d + self.logdet - lowrank_logdet(W1, D1f)) + 0.5 * mahalanobis


def pepper_kl(M1: Tensor, W1: Tensor, D1: Tensor, M0: Tensor, W0: Tensor, D0: Tensor, G: Tensor | None = None
              ) -> Tensor:
    """``KL(q1 || q0)`` of two PePPER search distributions, ``(*B,)``:

    ``tr(G)/2 [tr(S0^-1 S1) - d + log det S0 - log det S1] + 1/2 tr(S0^-1 (M1 - M0) G (M1 - M0)^T)``
    with ``S = W W^T + D``, through Woodbury (``W0`` and ``W1`` may have different ``n``).

    ``G = I`` (the default) gives the KL of the distributions of ``Theta`` (``p`` independent
    columns). ``G = sum_t q_t u_t u_t^T`` (``u = phi / |phi|``, weights ``q_t`` summing to 1)
    gives the ``q``-weighted mean over steps of the KL of the action's distributions
    ``N(M phi_t, |phi_t|^2 S)`` (3.8): the metric in which the action-space mean update
    (3.16) moves, whatever its least-squares solve does along directions no step sees.

    Args:
        M1, M0: ``(*B, d, p)``; W1, W0: ``(*B, d, n)``; D1, D0: ``(*B, d)`` or ``(*B, 1)``;
        G: ``(*B, p, p)`` symmetric PSD, or None.

    >>> M, W, D = torch.zeros(2, 1), torch.tensor([[1.0], [0.0]]), torch.ones(2)
    >>> float(pepper_kl(M, W, D, M, W, D))
    0.0
    """
    return _Reference(W0, D0).kl(M1 - M0, W1, D1, G)


def entropy_projection(W: Tensor, D: Tensor, W_old: Tensor, D_old: Tensor, p: int, gamma: float | None
                       ) -> tuple[Tensor, Tensor]:
    """``W, D`` scaled (``sqrt(c) W``, ``c D``, ``c >= 1``) where their entropy is more than
    ``gamma`` nats per parameter (``d p`` of them) below that of ``W_old, D_old``, so that the
    loss is exactly ``gamma`` there; unchanged elsewhere (and everywhere for ``gamma=None``).

    Args:
        W: ``(*B, d, n)``; D: ``(*B, d)`` or ``(*B, 1)``; the old ones alike.

    >>> W, D = torch.zeros(1, 1), torch.full((1,), 0.01)
    >>> entropy_projection(W, D, W, torch.ones(1), 1, 0.5)[1]  # std 1 -> at most exp(-0.5)
    tensor([0.3679])
    """
    if gamma is None:
        return W, D
    d = W.shape[-2]
    deficit = (lowrank_logdet(W_old, D_old) - lowrank_logdet(W, D)) / d - 2.0 * gamma  # log c needed
    c = torch.exp(deficit.clamp_min(0.0))  # (*B,)
    return W * c.sqrt()[..., None, None], D * c.unsqueeze(-1)


@dataclass
class EMMoments:
    """The weighted moments of one batch that the step control needs, ``*B`` learners:
    ``Saa = sum w a a^T`` ``(*B, d, d)``, ``A = sum w a phi^T`` ``(*B, d, p)``,
    ``B = sum w phi phi^T`` ``(*B, p, p)`` and ``total = sum Q`` ``(*B,)``, with
    ``w = Q / |phi|^2`` (3.16). ``G = B / total = sum Q u u^T / sum Q`` (``u = phi / |phi|``)
    is the metric of :func:`pepper_kl` for this batch (:attr:`G`)."""

    Saa: Tensor
    A: Tensor
    B: Tensor
    total: Tensor

    @property
    def G(self) -> Tensor:
        """``(*B, p, p)``: the weighted mean of ``u u^T`` over the samples, trace 1."""
        return self.B / self.total[..., None, None]

    def cross(self, c: Tensor, e: Tensor) -> Tensor:
        """``sum w (a - c phi)(a - e phi)^T / sum Q`` for means ``c, e: (*B, d, p)`` -> ``(*B, d, d)``."""
        At, et = self.A.transpose(-1, -2), e.transpose(-1, -2)
        return (self.Saa - self.A @ et - c @ At + c @ self.B @ et) / self.total[..., None, None]


def em_moments(a: Tensor, phi: Tensor, Q: Tensor) -> EMMoments:
    """:class:`EMMoments` of the samples ``a: (*B, N, d)``, ``phi: (*B, N, p)``, ``Q: (*B, N)``."""
    w, _ = feature_weights(Q, phi)
    wa, wphi = w.unsqueeze(-1) * a, w.unsqueeze(-1) * phi
    return EMMoments(Saa=wa.transpose(-1, -2) @ a, A=wa.transpose(-1, -2) @ phi, B=phi.transpose(-1, -2) @ wphi,
                     total=Q.sum(-1))


class _Regularised:
    """:func:`regularised_update` for many shares ``alpha`` of one batch: everything that does
    not depend on ``alpha`` is computed once. With ``Delta = M_old - M_new`` the mean is
    ``M_new + alpha Delta``, the centre ``c = M_new + beta Delta`` (``beta = centre + (1 -
    centre) alpha``) and the E-step's mean ``e`` alike (or ``M_old``), so the data's
    moments about them are bilinear in their two ``beta``s: four ``d x d`` matrices."""

    def __init__(self, m: EMMoments, M_new: Tensor, M_old: Tensor, W_old: Tensor, D_old: Tensor, *,
                 centre: float, estep_at_old_mean: bool, isotropic: bool, floor: float) -> None:
        self.M_new = M_new
        self.centre, self.at_old, self.isotropic, self.floor = centre, estep_at_old_mean, isotropic, floor
        self.ref = _Reference(W_old, D_old)
        G = m.G
        delta = M_old - M_new
        tot = m.total[..., None, None]
        self.X00 = m.cross(M_new, M_new)
        self.Xd0 = (M_new @ m.B - m.A) @ delta.transpose(-1, -2) / tot  # the part of cross(x, y) linear in y's beta
        self.Xdd = delta @ G @ delta.transpose(-1, -2)  # Delta B Delta^T / sum Q
        self.S_old = W_old @ W_old.transpose(-1, -2) + torch.diag_embed(self.ref.D)
        eye = torch.eye(W_old.shape[-1], dtype=W_old.dtype, device=W_old.device)
        self.C = torch.cholesky_solve(eye.expand_as(self.ref.L), self.ref.L)
        self.delta = delta

    def _cross(self, bx: Tensor, by: Tensor) -> Tensor:
        """``cross(M_new + bx Delta, M_new + by Delta)`` for ``bx, by: (*B, 1, 1)``."""
        return self.X00 + by * self.Xd0 + bx * self.Xd0.transpose(-1, -2) + bx * by * self.Xdd

    def __call__(self, alpha: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        al = alpha[..., None, None]
        M = self.M_new + al * self.delta
        bc = self.centre + (1 - self.centre) * al  # the centre's beta
        be = torch.ones_like(bc) if self.at_old else bc  # the E-step mean's (M_old: beta = 1)

        def mixed(bx, by):  # (1 - alpha) the data's moments + alpha the pseudo-batch's
            return (1 - al) * self._cross(bx, by) + al * (self.S_old + (1 - bx) * (1 - by) * self.Xdd)

        R_ce = mixed(bc, be)
        R_ee = R_ce if not self.at_old else mixed(be, be)
        R_cc = R_ce if not self.at_old else mixed(bc, bc)
        K = self.ref.K
        S_rz = R_ce @ K.transpose(-1, -2)  # sum w r E[z]^T / sum Q
        S_zz = self.C + K @ R_ee @ K.transpose(-1, -2)  # sum w E[z z^T] / sum Q (sum w |phi|^2 = sum Q)
        S_zz = 0.5 * (S_zz + S_zz.transpose(-1, -2))
        W = torch.cholesky_solve(S_rz.transpose(-1, -2), torch.linalg.cholesky(S_zz)).transpose(-1, -2)  # (3.20)
        D = torch.diagonal(R_cc, dim1=-2, dim2=-1) - 2.0 * (W * S_rz).sum(-1) + ((W @ S_zz) * W).sum(-1)  # (3.31)
        if self.isotropic:
            D = D.mean(-1, keepdim=True)  # sigma^2' = trace / d (3.23)
        return M, W, D.clamp_min(self.floor)


def regularised_update(m: EMMoments, alpha: Tensor, M_new: Tensor, M_old: Tensor, W_old: Tensor, D_old: Tensor, *,
                       centre: float = 0.0, estep_at_old_mean: bool = False, isotropic: bool = False,
                       floor: float = 0.0) -> tuple[Tensor, Tensor, Tensor]:
    """PePPER's EM update of the samples plus a pseudo-batch with the samples' own features and
    actions from the old distribution, the pseudo-batch holding the share ``alpha`` of the
    weight (see the module's text), ``(M, W, D)``.

    Its mean is ``M = (1 - alpha) M_new + alpha M_old`` (``M_new``: the plain mean update,
    :func:`~torch_pepper.functional.mean_update`, whose solve is never repeated); the
    exploration is measured from ``(1 - centre) M + centre M_old`` and the E-step taken there
    (or at ``M_old`` with ``estep_at_old_mean``), with the old ``W, D``, as in
    :class:`~torch_pepper.PePPERLoss`. ``alpha = 0`` is that loss's update (up to rounding),
    ``alpha = 1`` gives back ``(M_old, W_old, D_old)`` (up to rounding, before the floor).

    Args:
        m: :func:`em_moments` of the batch. alpha: ``(*B,)`` in ``[0, 1]``.
        M_new, M_old: ``(*B, d, p)``; W_old: ``(*B, d, n)``; D_old: ``(*B, d)`` or ``(*B, 1)``.

    Returns:
        ``M: (*B, d, p)``, ``W: (*B, d, n)``, ``D`` shaped like ``D_old``, floored at ``floor``.
    """
    return _Regularised(m, M_new, M_old, W_old, D_old, centre=centre, estep_at_old_mean=estep_at_old_mean,
                        isotropic=isotropic, floor=floor)(alpha)


def trust_region_share(m: EMMoments, M_new: Tensor, M_old: Tensor, W_old: Tensor, D_old: Tensor, *,
                       epsilon: float, gamma: float | None = None, iterations: int = 20, centre: float = 0.0,
                       estep_at_old_mean: bool = False, isotropic: bool = False, floor: float = 0.0) -> Tensor:
    """The least share ``alpha`` of the old distribution's pseudo-batch whose update
    (:func:`regularised_update`, same keywords), after :func:`entropy_projection` with
    ``gamma``, keeps ``KL(new || old) <= epsilon`` in the batch's metric ``G``
    (:func:`pepper_kl`); by bisection on ``alpha`` in ``[0, 1]``, batched (``iterations``
    halvings: ``2^-20``).

    ``alpha = 1`` (the old distribution, KL 0) always satisfies the bound, and the returned
    share is the feasible end of the final bracket, so the bound holds at the result even
    where the KL is not monotone in ``alpha``.

    Returns:
        ``alpha: (*B,)``.
    """
    if not (epsilon > 0 and math.isfinite(epsilon)):
        raise ValueError(f"the KL bound epsilon must be a positive number, got {epsilon}")
    update = _Regularised(m, M_new, M_old, W_old, D_old, centre=centre, estep_at_old_mean=estep_at_old_mean,
                          isotropic=isotropic, floor=floor)
    p = M_old.shape[-1]

    def feasible(alpha: Tensor) -> Tensor:
        M, W, D = update(alpha)
        W, D = entropy_projection(W, D, W_old, D_old, p, gamma)
        return update.ref.kl(M - M_old, W, D, m.G) <= epsilon

    lo, hi = torch.zeros_like(m.total), torch.ones_like(m.total)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        good = feasible(mid)
        lo, hi = torch.where(good, lo, mid), torch.where(good, mid, hi)
    return hi
