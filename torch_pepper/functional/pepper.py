"""PePPER's EM: the mean (3.16), the E-step (3.12, 3.13), W (3.20), D (3.31, 3.23), and the
objectives they are stationary points of (3.8, 3.14-3.17)."""

from __future__ import annotations

import torch
from torch import Tensor

from .rewards import _total_weight

__all__ = [
    "EXCITATION_THRESHOLD",
    "COLLINEARITY_THRESHOLD",
    "E_STEP_ROUNDING",
    "feature_weights",
    "feature_excitation",
    "excited_features",
    "mean_update",
    "pepper_e_step",
    "latent_moments",
    "pepper_w_update",
    "pepper_noise_update",
    "gaussian_log_likelihood",
    "pepper_marginal_log_likelihood",
    "pepper_expected_log_likelihood",
]


def feature_weights(Q: Tensor, phi: Tensor) -> tuple[Tensor, Tensor]:
    """``w = Q / |phi|^2`` (zero where ``Q = 0``) and ``|phi|^2 = trace(phi phi^T)``.

    Args:
        Q: ``(*B, N)``; phi: ``(*B, N, p)``.

    Returns:
        ``w``: ``(*B, N)``, ``phi_sq``: ``(*B, N)``.
    """
    phi_sq = (phi * phi).sum(-1)
    if ((Q > 0) & (phi_sq <= 0)).any():
        raise ValueError("a weighted sample has all-zero features (|phi|^2 = 0)")
    w = torch.where(Q > 0, Q / torch.where(phi_sq > 0, phi_sq, torch.ones_like(phi_sq)), 0.0)
    return w, phi_sq


#: A feature axis ``j`` is unexcited when ``B_jj < EXCITATION_THRESHOLD * max_k B_kk``
#: (:func:`feature_excitation`). The thesis's arm (19 bumps, centres 1..55, variance 3, over
#: 50 steps) measures at least 5.7e-7 (its last bump, centre 55, at its reward-to-go weight),
#: about 60x above; a bump whose centre lies ~3 spacings beyond every reached step (values
#: ~exp(-10) of the others', squared) falls below it.
EXCITATION_THRESHOLD = 1e-8
#: The smallest eigenvalue of the unit-diagonal normal equations the exact solve accepts; the
#: thesis's arm measures at least 5.3e-3 (about 50x above); a duplicated feature (or a
#: scaled copy of one) gives ~0, below 1e-6 in float32.
COLLINEARITY_THRESHOLD = 1e-4


def _relative_excitation(w: Tensor, phi: Tensor) -> Tensor:
    """``B_jj / max_k B_kk`` from ``w: (*B, N)``, ``phi: (*B, N, p)`` (``B_jj = sum w phi_j^2``) -> ``(*B, p)``."""
    b = (w.unsqueeze(-1) * phi * phi).sum(-2)  # diag(sum w phi phi^T), without the p x p product
    top = b.amax(-1, keepdim=True)
    return b / torch.where(top > 0, top, torch.ones_like(top))


def feature_excitation(phi: Tensor, Q: Tensor) -> Tensor:
    """Each feature's relative excitation ``B_jj / max_k B_kk`` in the mean update's normal
    equations ``B = sum w phi phi^T`` (3.16), ``w = Q / |phi|^2``: how much the weighted,
    valid samples of this update carry feature ``j``, relative to the best-carried feature.

    Args:
        phi: ``(*B, N, p)``; Q: ``(*B, N)`` weights ``>= 0`` (0 on masked steps).

    Returns:
        ``(*B, p)`` in ``[0, 1]``.

    >>> phi = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # feature 1 never reached
    >>> feature_excitation(phi, torch.ones(2))
    tensor([1., 0.])
    """
    return _relative_excitation(feature_weights(Q, phi)[0], phi)


def excited_features(phi: Tensor, Q: Tensor) -> Tensor:
    """``feature_excitation(phi, Q) >= EXCITATION_THRESHOLD``: ``(*B, p)`` bool, the feature
    axes this update's samples determine (the others keep their old mean and, for PoWER's
    per-parameter covariances, their old exploration).

    >>> excited_features(torch.tensor([[1.0, 1e-6], [1.0, 0.0]]), torch.ones(2))
    tensor([ True, False])
    """
    return feature_excitation(phi, Q) >= EXCITATION_THRESHOLD


def mean_update(a: Tensor, phi: Tensor, Q: Tensor, M_old: Tensor | None = None) -> Tensor:
    """Basis-weighted mean, Eq. (3.16) (PePPER and PoWER alike; independent of W and D):

    ``M' = [sum w a phi^T] [sum w phi phi^T]^-1``, ``w = Q / |phi|^2``.

    It maximises ``sum Q log N(a; M phi, |phi|^2 Sigma)`` over ``M`` for any fixed ``Sigma``.

    Unexcited directions (beyond the thesis). The normal equations ``M B = A`` determine
    ``M`` only along the feature directions the weighted, valid samples excite: episodes that
    end early never reach the steps of late time features, whose columns of ``B`` are then 0
    (a singular ``B``, NaN from the solve) or carried by the tails of the Gaussians alone
    (``exp(-10)`` of the other features' values, so that least squares amplifies the
    residuals of the reached steps into huge entries of those columns). The rule:

    1. Axes: feature ``j`` is unexcited when its relative excitation
       ``B_jj / max_k B_kk`` (:func:`feature_excitation`) is below
       :data:`EXCITATION_THRESHOLD` (1e-8).
    2. Directions: the excited block is scaled to unit diagonal (``S B S``,
       ``S = diag(B_jj^-1/2)``: invariant to each feature's scale and to the weights' scale);
       its eigen-directions with eigenvalue below :data:`COLLINEARITY_THRESHOLD` (1e-4) are
       unexcited too (a duplicated feature, collinear tails).
    3. If no axis and no direction of a learner is unexcited, ``M'`` is the exact solve above,
       bit for bit (the thesis's arm never leaves this path: its smallest relative excitation
       is 5.7e-7, its smallest scaled eigenvalue 5.3e-3). Otherwise ``M'`` is the
       least-squares solution closest to ``M_old``:
       ``M' = M_old + (A - M_old B) S V_+ diag(1/lambda_+) V_+^T S`` over the kept
       eigen-pairs ``(lambda_+, V_+)`` of ``S B S``: every unexcited axis keeps its column
       of ``M_old`` exactly, every unexcited direction its old component; no NaN, no blow-up.

    What the rule leaves to the exact solve: a feature excited above the thresholds but far
    less than the others (relative excitation ~1e-7 to 1e-3: reached only by the last steps
    of a few rollouts) is fitted as least squares fits it, and can take large values where
    its feature is small (with early-ending episodes, PoWER's fixed ``power-static``
    exploration shows it most). A stricter threshold would take the thesis's own arm, whose
    last bump is excited at 5.7e-7, off the exact update.

    Args:
        a: ``(*B, N, d)`` actions; phi: ``(*B, N, p)`` features; Q: ``(*B, N)`` weights >= 0.
        M_old: ``(*B, d, p)`` the mean the unexcited directions keep; ``None``: 0 (the
            minimum-norm least-squares solution there).

    Returns:
        ``M'``: ``(*B, d, p)``.

    >>> phi = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # feature 1 never reached
    >>> M = mean_update(torch.tensor([[2.0], [4.0]]), phi, torch.ones(2), M_old=torch.tensor([[0.0, 7.0]]))
    >>> M.round(decimals=4)  # the reached feature: the mean action; the other keeps M_old
    tensor([[3., 7.]])
    """
    _total_weight(Q)
    w, _ = feature_weights(Q, phi)
    wphi = w.unsqueeze(-1) * phi  # (*B, N, p)
    A = a.transpose(-1, -2) @ wphi  # sum w a phi^T: (*B, d, p)
    B = phi.transpose(-1, -2) @ wphi  # sum w phi phi^T: (*B, p, p), symmetric PSD
    p = B.shape[-1]
    eye = torch.eye(p, dtype=B.dtype, device=B.device)
    excited = _relative_excitation(w, phi) >= EXCITATION_THRESHOLD  # (*B, p)
    s = torch.where(excited, torch.diagonal(B, dim1=-2, dim2=-1).clamp_min(torch.finfo(B.dtype).tiny).rsqrt(),
                    torch.zeros((), dtype=B.dtype, device=B.device))
    Bs = s.unsqueeze(-1) * B * s.unsqueeze(-2)  # unit diagonal on the excited axes, 0 elsewhere
    exact = excited.all(-1) & (torch.linalg.cholesky_ex(Bs - COLLINEARITY_THRESHOLD * eye).info == 0)  # (*B,)
    if bool(exact.all()):
        # M B = A  <=>  B M^T = A^T (B symmetric); a solve, never an inverse
        return torch.linalg.solve(B, A.transpose(-1, -2)).transpose(-1, -2)
    if M_old is None:
        M_old = torch.zeros_like(A)
    M_old = M_old.to(A.dtype).expand_as(A)
    # exact learners: the same solve (batched solves are per matrix); the others solve I
    B_safe = torch.where(exact[..., None, None], B, eye)
    M_exact = torch.linalg.solve(B_safe, A.transpose(-1, -2)).transpose(-1, -2)
    lam, V = torch.linalg.eigh(Bs)  # (*B, p), (*B, p, p)
    keep = lam > COLLINEARITY_THRESHOLD
    inv = torch.where(keep, 1.0 / torch.where(keep, lam, torch.ones_like(lam)), torch.zeros_like(lam))
    Bs_pinv = (V * inv.unsqueeze(-2)) @ V.transpose(-1, -2)  # (S B S)^+ over the kept directions
    G = A - M_old @ B  # the gradient of the weighted least squares at M_old: (*B, d, p)
    M_fallback = M_old + ((G * s.unsqueeze(-2)) @ Bs_pinv) * s.unsqueeze(-2)  # M_old + G S (S B S)^+ S
    return torch.where(exact[..., None, None], M_exact, M_fallback)


#: The share of the identity in ``I + W^T D^-1 W`` that its entries' rounding error may reach
#: before :func:`pepper_e_step` computes a learner in float64: ``eps * max diag``. The thesis's
#: runs stay far below it (the arm at its variance floor 1e-6: at most 0.004).
E_STEP_ROUNDING = 0.1


def _factor_latent_precision(W: Tensor, D: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``D^-1 W`` ``(*B, d, n)``, the latent precision ``P = I + W^T D^-1 W`` ``(*B, n, n)``, its
    Cholesky factor and ``torch.linalg.cholesky_ex``'s ``info`` ``(*B,)`` (non-zero where the
    dtype's rounding has made ``P``, exactly ``>= I``, indefinite): what the E-step and the step
    control's Woodbury forms share. ``D``: ``(*B, d)`` or ``(*B, 1)``."""
    Wd = W / D.unsqueeze(-1)  # D^-1 W
    eye = torch.eye(W.shape[-1], dtype=W.dtype, device=W.device)
    P = eye + W.transpose(-1, -2) @ Wd  # C^-1 = I + W^T D^-1 W, SPD
    L, info = torch.linalg.cholesky_ex(P)
    return Wd, P, L, info


def pepper_e_step(r: Tensor, W: Tensor, D: Tensor) -> tuple[Tensor, Tensor]:
    """Posterior of the latent ``z = Z^T phi`` given a residual, Eqs. (3.12, 3.13), Alg. 2.

    ``C = (I + W^T D^-1 W)^-1``, ``E[z] = C W^T D^-1 r``, ``E[z z^T] = |phi|^2 C + E[z] E[z]^T``.
    (``C`` is ``sigma^2`` times Alg. 1's ``(sigma^2 I + W^T W)^-1``, so ``E[z z^T]`` carries no
    extra ``sigma^2``.)

    Args:
        r: ``(*B, N, d)`` residuals ``a - M phi``.
        W: ``(*B, d, n)``.
        D: ``(*B, d)`` diagonal noise, or ``(*B, 1)`` for the isotropic ``sigma^2``.

    Returns:
        ``Ez``: ``(*B, N, n)`` and ``C``: ``(*B, n, n)`` (the posterior covariance is
        ``|phi|^2 C``). Below float64, a learner whose ``I + W^T D^-1 W`` the dtype does not
        resolve (:data:`E_STEP_ROUNDING`) is computed in float64 and returned in the dtype.
    """
    Wd, P, L, info = _factor_latent_precision(W, D)
    eye = torch.eye(W.shape[-1], dtype=W.dtype, device=W.device)
    if W.dtype == torch.float64 and bool((info != 0).any()):
        torch.linalg.cholesky(P)  # raises torch's error, naming the batch element
    C = torch.cholesky_solve(eye.expand_as(P), L)  # (*B, n, n)
    # E[z] = C W^T D^-1 r for every sample at once: solve P X = (D^-1 W)^T r^T
    Ez = torch.cholesky_solve(Wd.transpose(-1, -2) @ r.transpose(-1, -2), L).transpose(-1, -2)
    if W.dtype != torch.float64:
        # P >= I exactly, but where D is tiny against W W^T (a variance floor far below the
        # exploration) the rounding error of P's entries approaches the I that keeps it
        # definite: C and E[z] lose the directions W barely spans, or P is no longer definite
        # at all. Those learners are computed in float64; all others bit for bit as before.
        rounding = torch.finfo(W.dtype).eps * torch.diagonal(P, dim1=-2, dim2=-1).amax(-1)  # (*B,)
        redo = (info != 0) | (rounding > E_STEP_ROUNDING)
        if bool(redo.any()):
            Ez64, C64 = pepper_e_step(r.double(), W.double(), D.double())
            Ez = torch.where(redo[..., None, None], Ez64.to(Ez.dtype), Ez)
            C = torch.where(redo[..., None, None], C64.to(C.dtype), C)
    return Ez, C


def latent_moments(r: Tensor, Ez: Tensor, C: Tensor, w: Tensor, phi_sq: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The weighted sufficient statistics the W and D updates share (3.20, 3.31).

    Args:
        r: ``(*B, N, d)`` residuals from the new mean; Ez: ``(*B, N, n)``; C: ``(*B, n, n)``;
        w: ``(*B, N)`` = ``Q / |phi|^2``; phi_sq: ``(*B, N)``.

    Returns:
        ``S_rr = diag(sum w r r^T)`` ``(*B, d)``, ``S_rz = sum w r E[z]^T`` ``(*B, d, n)`` and
        ``S_zz = sum w E[z z^T] = (sum w |phi|^2) C + sum w E[z] E[z]^T`` ``(*B, n, n)``.
    """
    wr = w.unsqueeze(-1) * r  # (*B, N, d)
    S_rr = (wr * r).sum(-2)
    S_rz = wr.transpose(-1, -2) @ Ez
    S_zz = (w * phi_sq).sum(-1)[..., None, None] * C + (w.unsqueeze(-1) * Ez).transpose(-1, -2) @ Ez
    return S_rr, S_rz, S_zz


def pepper_w_update(S_rz: Tensor, S_zz: Tensor) -> Tensor:
    """``W' = [sum w r E[z]^T] [sum w E[z z^T]]^-1``, Eq. (3.20), from :func:`latent_moments`.

    Args:
        S_rz: ``(*B, d, n)``; S_zz: ``(*B, n, n)`` (symmetric positive definite).

    Returns:
        ``W'``: ``(*B, d, n)``.
    """
    L = torch.linalg.cholesky(S_zz)
    return torch.cholesky_solve(S_rz.transpose(-1, -2), L).transpose(-1, -2)


def pepper_noise_update(
    S_rr: Tensor, S_rz: Tensor, S_zz: Tensor, Q: Tensor, W_new: Tensor, *, isotropic: bool, floor: float
) -> Tensor:
    """Diagonal ``D'`` (3.31, Alg. 2) or isotropic ``sigma^2'`` (3.23, Alg. 1).

    ``D' = diag[sum w (r r^T - 2 W' E[z] r^T + W' E[z z^T] W'^T)] / sum Q``; the isotropic
    ``sigma^2' = trace[same sum] / (d sum Q)``. The denominator is the plain sum of ``Q`` over
    the selected, unmasked samples. The result is floored at ``floor``.

    Args:
        S_rr, S_rz, S_zz: from :func:`latent_moments`; Q: ``(*B, N)``; W_new: ``(*B, d, n)``.

    Returns:
        ``(*B, d)``, or ``(*B, 1)`` when ``isotropic``.
    """
    cross = (W_new * S_rz).sum(-1)  # diag(W' sum w Ez r^T): (*B, d)
    quad = ((W_new @ S_zz) * W_new).sum(-1)  # diag(W' S_zz W'^T): (*B, d)
    diag = (S_rr - 2.0 * cross + quad) / _total_weight(Q).unsqueeze(-1)
    if isotropic:
        diag = diag.mean(-1, keepdim=True)  # trace / d
    return diag.clamp_min(floor)


def gaussian_log_likelihood(x: Tensor, cov: Tensor) -> Tensor:
    """``log N(x; 0, cov)`` for ``x: (..., m)`` and ``cov: (..., m, m)`` (broadcasting)."""
    L = torch.linalg.cholesky(cov)
    sol = torch.linalg.solve_triangular(L, x.unsqueeze(-1), upper=False).squeeze(-1)
    m = x.shape[-1]
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * ((sol * sol).sum(-1) + logdet + m * torch.log(torch.tensor(2 * torch.pi, dtype=x.dtype)))


def pepper_marginal_log_likelihood(
    a: Tensor, phi: Tensor, Q: Tensor, M: Tensor, W: Tensor, D: Tensor
) -> Tensor:
    """``sum Q log N(a; M phi, |phi|^2 (W W^T + D))`` (3.8, 3.14-3.16), per learner ``(*B,)``.

    The objective whose stationary point in ``M`` is :func:`mean_update`.
    Samples with ``Q = 0`` drop out.
    """
    phi_sq = (phi * phi).sum(-1)  # (*B, N)
    r = a - phi @ M.transpose(-1, -2)  # (*B, N, d)
    cov0 = W @ W.transpose(-1, -2) + torch.diag_embed(D.expand(W.shape[:-1]))  # (*B, d, d)
    safe = torch.where(Q > 0, phi_sq, torch.ones_like(phi_sq))
    ll = gaussian_log_likelihood(r, safe[..., None, None] * cov0.unsqueeze(-3))
    return (Q * torch.where(Q > 0, ll, torch.zeros_like(ll))).sum(-1)


def pepper_expected_log_likelihood(
    r: Tensor, phi: Tensor, Q: Tensor, Ez: Tensor, C: Tensor, W: Tensor, D: Tensor
) -> Tensor:
    """Expected complete-data bound ``sum Q E[log p(a | z)]`` (3.1, 3.17, 3.27), ``(*B,)``.

    ``log p(a | z) = -d/2 log(2 pi |phi|^2) - 1/2 log det D
    - (r - W z)^T D^-1 (r - W z) / (2 |phi|^2)`` with ``E[z] = Ez``,
    ``E[z z^T] = |phi|^2 C + Ez Ez^T`` held fixed (the E-step statistics). The prior of ``z``
    does not depend on ``W`` or ``D`` and is left out. Stationary at :func:`pepper_w_update`
    and :func:`pepper_noise_update` (without floor).
    """
    d = r.shape[-1]
    phi_sq = (phi * phi).sum(-1)
    w, _ = feature_weights(Q, phi)
    Dfull = D.expand(W.shape[:-1])  # (*B, d)
    S_rr, S_rz, S_zz = latent_moments(r, Ez, C, w, phi_sq)
    quad = (
        (S_rr / Dfull).sum(-1)  # sum w r^T D^-1 r
        - 2.0 * ((W * S_rz).sum(-1) / Dfull).sum(-1)  # sum w r^T D^-1 W Ez
        + ((W.transpose(-1, -2) @ (W / Dfull.unsqueeze(-1))) * S_zz).sum((-1, -2))  # tr(W^T D^-1 W S_zz)
    )
    safe = torch.where(Q > 0, phi_sq, torch.ones_like(phi_sq))
    const = (Q * (-0.5 * d) * torch.log(2 * torch.pi * safe)).sum(-1)
    return const - 0.5 * Q.sum(-1) * torch.log(Dfull).sum(-1) - 0.5 * quad
