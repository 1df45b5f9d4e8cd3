"""The maths of PePPER and PoWER as pure tensor functions (thesis Ch. 2-3).

No state, no ``nn.Module``, no TensorDict: every function takes tensors and returns tensors,
batched over any leading learner dims ``*B``. Equation numbers are the thesis's
(K. S. Luck, *Latent Space Reinforcement Learning*, TU Darmstadt 2014).

Shapes: ``d`` action dims, ``p`` features, ``n`` latent dims, ``H`` rollouts, ``T`` steps,
``N`` samples (the selected rollouts' unmasked steps flattened, ``N = k T``).

Samples that must not count (steps after an episode's end, rollouts not selected) simply
carry ``Q = 0``: every sum below is weighted by ``Q``, so they drop out exactly.

>>> import torch
>>> r = torch.tensor([[1.0, 2.0, 3.0]])
>>> reward_to_go(r)
tensor([[6., 5., 3.]])
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "check_rewards",
    "valid_mask",
    "reward_to_go",
    "exp_reward",
    "select_elites",
    "gather_rollouts",
    "feature_weights",
    "mean_update",
    "pepper_e_step",
    "latent_moments",
    "pepper_w_update",
    "pepper_noise_update",
    "pepper_marginal_log_likelihood",
    "pepper_expected_log_likelihood",
    "latent_column_variances",
    "principal_axes",
    "prune_latent_column",
    "grow_latent_column",
    "power_covariance_update",
    "power_joint_update",
    "gaussian_log_likelihood",
    "effective_sample_size",
    "reps_kl",
    "reps_temperature",
    "reps_weights",
    "feature_credit",
]


# ----------------------------------------------------------------------------- rewards


def check_rewards(r: Tensor, name: str = "reward") -> None:
    """Raise a ``ValueError`` unless ``r`` is finite and non-negative (EM's improper probabilities).

    >>> check_rewards(torch.tensor([-1.0]))
    Traceback (most recent call last):
    ...
    ValueError: reward has negative entries (min -1.0): EM needs rewards >= 0 ...
    """
    if not torch.isfinite(r).all():
        bad = "NaN" if torch.isnan(r).any() else "infinite"
        raise ValueError(
            f"{name} contains {bad} values: the rollout data is broken (check the environment, "
            "or pass costs through a reward transform such as exp_reward)"
        )
    if (r < 0).any():
        raise ValueError(
            f"{name} has negative entries (min {r.min().item():.4g}): EM needs rewards >= 0 "
            "('improper probabilities'); pass a cost or signed reward through the exponential "
            "reward transform (temperature=..., Eq. 2.13)"
        )


def valid_mask(done: Tensor) -> Tensor:
    """Steps that belong to the episode: no ``done`` strictly before them.

    Args:
        done: ``(*B, H, T)`` bool, ``done[..., t]`` is True on the step that ended the episode.

    Returns:
        ``(*B, H, T)`` bool mask.

    >>> valid_mask(torch.tensor([False, True, True, False]))
    tensor([ True,  True, False, False])
    """
    done = done.to(torch.long)
    return (done.cumsum(-1) - done) == 0


def reward_to_go(r: Tensor, mask: Tensor | None = None) -> Tensor:
    """``Q_t = sum_{t' >= t} r_t'`` (2.16); masked steps contribute nothing and get ``Q = 0``.

    Args:
        r: ``(*B, H, T)`` rewards.
        mask: optional ``(*B, H, T)`` bool, True on valid steps.

    Returns:
        ``Q``: ``(*B, H, T)``.
    """
    if mask is not None:
        r = torch.where(mask, r, torch.zeros((), dtype=r.dtype, device=r.device))
    Q = r.flip(-1).cumsum(-1).flip(-1)
    if mask is not None:
        Q = torch.where(mask, Q, torch.zeros((), dtype=Q.dtype, device=Q.device))
    return Q


def exp_reward(reward: Tensor, temperature: float, dims: tuple[int, ...] = (-2, -1)) -> Tensor:
    """The exponential reward transform ``exp(-lambda * cost)`` of Eq. (2.13), in log space.

    ``reward`` is a signed reward (minus a cost), so the transform is
    ``exp(lambda * reward)``. It is computed as ``exp(lambda * (reward - max reward))`` with
    the max taken over ``dims`` (by default all rollouts and steps of one learner): every EM
    update is invariant to scaling all of a learner's rewards by one positive number, so the
    shift changes nothing -- except that the best sample gets weight 1 and large costs can no
    longer underflow to all-zero weights.

    Args:
        reward: ``(*B, H, T)``, finite.
        temperature: ``lambda > 0``.
        dims: the dims one learner's samples span.

    >>> exp_reward(torch.tensor([[-1000.0, -1001.0]]), 1.0, dims=(-1,))
    tensor([[1.0000, 0.3679]])
    """
    if not temperature > 0:
        raise ValueError(f"temperature (lambda) must be > 0, got {temperature}")
    if not torch.isfinite(reward).all():
        raise ValueError("reward contains NaN or infinite values: the rollout data is broken")
    top = reward.amax(dim=dims, keepdim=True)
    return torch.exp(temperature * (reward - top))


def select_elites(returns: Tensor, k: int) -> Tensor:
    """Indices of the ``k`` rollouts with the highest total return ``Q_1``.

    Args:
        returns: ``(*B, H)``.
        k: number kept, ``1 <= k <= H``.

    Returns:
        ``(*B, k)`` long indices, best first.
    """
    H = returns.shape[-1]
    if not 1 <= k <= H:
        raise ValueError(f"elites k={k} must be between 1 and the number of rollouts H={H}")
    return returns.topk(k, dim=-1, sorted=True).indices


def gather_rollouts(x: Tensor, idx: Tensor, batch_dims: int) -> Tensor:
    """Pick rollouts ``idx`` (``(*B, k)``) from ``x`` of shape ``(*B, H, ...)`` -> ``(*B, k, ...)``.

    Whole rows are copied through one flat index (much faster than an elementwise
    ``gather`` with a broadcast index, and it works on expanded views).
    """
    B = x.shape[:batch_dims]
    H = x.shape[batch_dims]
    nb = int(torch.Size(B).numel())
    offsets = torch.arange(nb, device=idx.device).reshape(*B, 1) * H if batch_dims else 0
    flat = (idx + offsets).reshape(-1)
    rows = x.reshape(nb * H, *x.shape[batch_dims + 1 :]).index_select(0, flat)
    return rows.reshape(*idx.shape, *x.shape[batch_dims + 1 :])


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


def feature_credit(r: Tensor, phi: Tensor, mask: Tensor | None = None) -> Tensor:
    """Each step's credit ``C_t = sum_s cos(phi_s, phi_t) r_s`` of a rollout (beyond the thesis).

    For tasks whose reward at step ``s`` depends on the action at ``s`` alone (no dynamics
    carry an action's effect forward, as for the kinematic arm), the parameters that drive
    step ``t`` -- the weights of the features active at ``t`` -- are judged by the rewards of
    the steps they also drive, in proportion to how much the features of the two steps
    overlap. It needs no time scale: the features give it. (For tasks with dynamics the
    return of the whole episode is the credit; see ``credit`` of the EM losses.)

    Args:
        r: ``(*B, H, T)`` rewards; phi: ``(*B, H, T, p)`` features; mask: ``(*B, H, T)``
            valid steps (others neither give nor get credit).

    Returns:
        ``(*B, H, T)``.
    """
    norm = phi.norm(dim=-1, keepdim=True)
    u = phi / torch.where(norm > 0, norm, torch.ones_like(norm))
    if mask is not None:
        r = torch.where(mask, r, torch.zeros_like(r))
    # u (u^T r): O(T p) per rollout, never the T x T kernel
    return (u @ (u.transpose(-1, -2) @ r.unsqueeze(-1))).squeeze(-1)


def effective_sample_size(weights: Tensor) -> Tensor:
    """``(sum w)^2 / sum w^2`` over the last dim: how many samples the weights really use."""
    return weights.sum(-1) ** 2 / (weights**2).sum(-1).clamp_min(torch.finfo(weights.dtype).tiny)


# ----------------------------------------------------------------------------- M (3.16)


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


def _total_weight(Q: Tensor) -> Tensor:
    total = Q.sum(-1)  # (*B,)
    if (total <= 0).any():
        raise ValueError(
            "all weights are zero for at least one learner (every selected reward is 0): "
            "the rewards underflowed or the task gave nothing; use a reward transform with a "
            "smaller temperature, or a cost through exp_reward, which cannot underflow"
        )
    return total


def mean_update(a: Tensor, phi: Tensor, Q: Tensor) -> Tensor:
    """Basis-weighted mean, Eq. (3.16) (PePPER and PoWER alike; independent of W and D):

    ``M' = [sum w a phi^T] [sum w phi phi^T]^-1``, ``w = Q / |phi|^2``.

    It maximises ``sum Q log N(a; M phi, |phi|^2 Sigma)`` over ``M`` for any fixed ``Sigma``.

    Args:
        a: ``(*B, N, d)`` actions; phi: ``(*B, N, p)`` features; Q: ``(*B, N)`` weights >= 0.

    Returns:
        ``M'``: ``(*B, d, p)``.
    """
    _total_weight(Q)
    w, _ = feature_weights(Q, phi)
    wphi = w.unsqueeze(-1) * phi  # (*B, N, p)
    A = a.transpose(-1, -2) @ wphi  # sum w a phi^T: (*B, d, p)
    B = phi.transpose(-1, -2) @ wphi  # sum w phi phi^T: (*B, p, p), symmetric PSD
    # M B = A  <=>  B M^T = A^T (B symmetric); a solve, never an inverse
    return torch.linalg.solve(B, A.transpose(-1, -2)).transpose(-1, -2)


# ----------------------------------------------------------------------------- E-step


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
        ``|phi|^2 C``).
    """
    n = W.shape[-1]
    Wd = W / D.unsqueeze(-1)  # D^-1 W: (*B, d, n)
    eye = torch.eye(n, dtype=W.dtype, device=W.device)
    P = eye + W.transpose(-1, -2) @ Wd  # C^-1 = I + W^T D^-1 W: (*B, n, n), SPD
    L = torch.linalg.cholesky(P)
    C = torch.cholesky_solve(eye.expand_as(P), L)  # (*B, n, n)
    # E[z] = C W^T D^-1 r for every sample at once: solve P X = (D^-1 W)^T r^T
    Ez = torch.cholesky_solve(Wd.transpose(-1, -2) @ r.transpose(-1, -2), L).transpose(-1, -2)
    return Ez, C


# ----------------------------------------------------------------------------- M-step, W and D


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


# ----------------------------------------------------------------------------- latent dim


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


# ----------------------------------------------------------------------------- PoWER


def power_covariance_update(
    e: Tensor, R: Tensor, *, kind: str, floor: float
) -> Tensor:
    """PoWER's exploration update (2.17; Kober & Peters 2011), per action dimension ``i``:

    ``Sigma_i' = sum_h R_h e_hi e_hi^T / sum_h R_h``, with ``e_h = Theta_h - M_old``.

    Args:
        e: ``(*B, k, d, p)`` exploration of the selected rollouts, from the OLD mean.
        R: ``(*B, k)`` total returns ``Q_1`` of those rollouts.
        kind: ``"diagonal"`` (one variance per parameter) or ``"full"`` (``p x p`` per dim).
        floor: lower bound on every variance (the diagonal of ``Sigma_i``).

    Returns:
        ``(*B, d, p)`` for ``"diagonal"``, ``(*B, d, p, p)`` for ``"full"``.
    """
    total = _total_weight(R)
    if kind == "diagonal":
        return (torch.einsum("...h,...hij->...ij", R, e * e) / total[..., None, None]).clamp_min(
            floor
        )
    if kind == "full":
        S = torch.einsum("...h,...hia,...hib->...iab", R, e, e) / total[..., None, None, None]
        p = S.shape[-1]
        eye = torch.eye(p, dtype=S.dtype, device=S.device)
        # floor the eigenvalues: a rank-deficient sample covariance (k < p) stays sampleable
        return S + floor * eye
    raise ValueError(f"unknown PoWER covariance kind {kind!r}; use 'diagonal' or 'full'")


def power_joint_update(r: Tensor, w: Tensor, Q: Tensor, *, floor: float) -> Tensor:
    """``power-joint``: one full ``d x d`` action covariance ``S' = sum w r r^T / sum Q``.

    PePPER's D-update with ``W = 0`` and a full matrix: PePPER without the low-rank
    structure. ``+ floor I`` keeps it positive definite.

    Args:
        r: ``(*B, N, d)`` residuals from the new mean; w: ``(*B, N)``; Q: ``(*B, N)``.

    Returns:
        ``S'``: ``(*B, d, d)``.
    """
    S = torch.einsum("...n,...ni,...nj->...ij", w, r, r) / _total_weight(Q)[..., None, None]
    eye = torch.eye(S.shape[-1], dtype=S.dtype, device=S.device)
    return S + floor * eye


# ----------------------------------------------------------------------------- objectives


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
