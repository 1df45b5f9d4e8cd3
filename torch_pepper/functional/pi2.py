"""PI^2 with covariance matrix adaptation (PI^2-CMA): per-step probabilities of the rollouts,
their exploration projected on each step's features, averaged over time, and the
exploration's covariance from the probabilities averaged over time the same way.

Papers: Theodorou, Buchli & Schaal 2010, "A Generalized Path Integral Control Approach to
Reinforcement Learning", JMLR 11, Table 2 (PI^2); Stulp & Sigaud 2012, "Path Integral Policy
Improvement with Covariance Matrix Adaptation", ICML, Sec. 3 (PI^2-CMA). No maintained
library implements them, hence these functions.

The policy is a matrix ``Theta`` (``d x p``), the action ``a_t = Theta phi_t``; every rollout
``k`` holds its exploration ``E_k = Theta_k - M`` for the whole episode, each row ``i``
(action dimension) drawn from ``N(0, Sigma_i)``. Shapes: ``H`` rollouts, ``T`` steps, ``d``
action dims, ``p`` features, ``*B`` independent learners. Masked steps (after an episode's
end) neither give nor get anything.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .power import floor_covariance
from .rewards import feature_credit, reward_to_go

__all__ = [
    "pi2_costs",
    "pi2_probabilities",
    "pi2_step_updates",
    "pi2_time_weights",
    "pi2_time_average",
    "pi2_averaged_probabilities",
    "pi2_covariance",
]

_CREDITS = ("episode", "features", "step")


def _check_credit(credit: str) -> None:
    if credit not in _CREDITS:
        raise ValueError(f"credit must be one of {_CREDITS}, got {credit!r}")


def pi2_costs(r: Tensor, phi: Tensor, mask: Tensor, credit: str = "episode") -> Tensor:
    """The cost ``S_{t,k}`` of every step of every rollout.

    ``credit="episode"`` (tasks with dynamics): the cost-to-go ``S_t = sum_{s >= t} -r_s``
    (Theodorou et al. 2010, Table 2, with no terminal or control cost: the task's reward is
    the whole cost). ``credit="features"`` (tasks whose step reward depends on that step's
    action alone, such as the kinematic arm): ``S_t = -C_t`` with the feature credit
    ``C_t = sum_s cos(phi_s, phi_t) r_s`` of :func:`~torch_pepper.functional.feature_credit`,
    the credit ``pepper-adaptive`` uses (beyond the papers). ``credit="step"`` (the same kind
    of task): ``S_t = -r_t``, each step's own cost, the immediate cost of the papers' per-step
    formulation with no cost-to-go.

    Args:
        r: ``(*B, H, T)`` rewards; phi: ``(*B, H, T, p)`` features; mask: ``(*B, H, T)`` bool,
            the valid steps.

    Returns:
        ``(*B, H, T)``, zero on masked steps.

    >>> pi2_costs(torch.tensor([[1.0, 2.0]]), torch.ones(1, 2, 1), torch.ones(1, 2, dtype=torch.bool))
    tensor([[-3., -2.]])
    """
    _check_credit(credit)
    if credit == "episode":
        return -reward_to_go(r, mask)
    S = -feature_credit(r, phi, mask) if credit == "features" else -r
    return torch.where(mask, S, torch.zeros_like(S))


def pi2_probabilities(S: Tensor, mask: Tensor, eliteness: float = 10.0) -> Tensor:
    """``P_{t,k} = exp(-h (S_{t,k} - min_k S_{t,k}) / (max_k S_{t,k} - min_k S_{t,k}))``,
    normalised over the rollouts ``k`` at every step (Theodorou et al. 2010, Table 2; the
    range-normalised exponent of Sec. 5 with ``h``, the paper's 10).

    The min and max run over the rollouts valid at step ``t``; the others get ``P = 0``; a
    step no rollout reached gets ``P = 0`` throughout. Equal costs give equal probabilities.
    Where every rollout is valid this is :func:`~torch_pepper.functional.pibb_weights` of
    ``-S_t`` at each step.

    Args:
        S: ``(*B, H, T)`` costs; mask: ``(*B, H, T)`` bool valid steps.

    Returns:
        ``(*B, H, T)``, summing to 1 over ``H`` at every step some rollout reached.

    >>> P = pi2_probabilities(torch.tensor([[0.0], [1.0]]), torch.ones(2, 1, dtype=torch.bool), 1.0)
    >>> P.squeeze(-1)
    tensor([0.7311, 0.2689])
    """
    inf = torch.tensor(float("inf"), dtype=S.dtype, device=S.device)
    some = mask.any(-2, keepdim=True)  # (*B, 1, T): a rollout reached step t
    lo = torch.where(mask, S, inf).amin(-2, keepdim=True)
    hi = torch.where(mask, S, -inf).amax(-2, keepdim=True)
    lo, hi = torch.where(some, lo, torch.zeros_like(lo)), torch.where(some, hi, torch.zeros_like(hi))
    span = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    logits = torch.where(mask, -eliteness * (S - lo) / span, -inf)  # exp(-h s_tk), stably below
    logits = torch.where(some, logits, torch.zeros_like(logits))  # no NaN from an all -inf column
    return torch.softmax(logits, dim=-2) * some


def pi2_step_updates(eps: Tensor, phi: Tensor, P: Tensor) -> Tensor:
    """Every step's update ``dTheta_t = sum_k P_{t,k} E_k M_{t,k}`` with the projection
    ``M_{t,k} = phi_{t,k} phi_{t,k}^T / |phi_{t,k}|^2`` (Theodorou et al. 2010, Table 2:
    ``M = R^-1 g g^T / (g^T R^-1 g)`` with ``g = phi`` and the control cost ``R = I``).

    Computed as ``sum_k P_{t,k} (E_k u_{t,k}) u_{t,k}^T``, ``u = phi / |phi|``, never forming
    the ``p x p`` projections. Steps with ``|phi| = 0`` or ``P = 0`` (masked) contribute nothing.

    Args:
        eps: ``(*B, H, d, p)`` the rollouts' exploration ``E_k``; phi: ``(*B, H, T, p)``;
            P: ``(*B, H, T)`` from :func:`pi2_probabilities`.

    Returns:
        ``(*B, T, d, p)``.

    >>> pi2_step_updates(torch.ones(1, 1, 2), torch.tensor([[[3.0, 4.0]]]), torch.ones(1, 1))
    tensor([[[0.8400, 1.1200]]])
    """
    norm = phi.norm(dim=-1, keepdim=True)
    u = phi / torch.where(norm > 0, norm, torch.ones_like(norm))  # (*B, H, T, p), 0 where phi = 0
    Eu = torch.einsum("...hdp,...htp->...htd", eps, u)  # E_k u_tk: (*B, H, T, d)
    return torch.einsum("...ht,...htd,...htp->...tdp", P, Eu, u)


def pi2_time_weights(phi: Tensor, mask: Tensor, credit: str = "episode") -> Tensor:
    """The weight ``w_{t,j}`` of step ``t`` in the time average of parameter column ``j``.

    ``credit="episode"``: ``w_{t,j} = (T - t) a_{t,j}`` (``t = 0..T-1``), the paper's weights
    (Theodorou et al. 2010, Table 2: ``(N - i) psi_j(t_i)``): early steps, whose cost-to-go
    covers more of the episode, count more. ``credit="features"`` or ``"step"``:
    ``w_{t,j} = a_{t,j}``, no ``(T - t)`` factor, since there every step's probability rests
    on that step's own credit.
    The activation ``a_{t,j}`` is ``|phi_{t,j}|`` averaged over the rollouts valid at ``t``
    (observation features can be negative and differ between rollouts; for time features it
    is the paper's basis function ``psi_j(t)``); 0 where no rollout reached ``t``.

    Args:
        phi: ``(*B, H, T, p)``; mask: ``(*B, H, T)`` bool valid steps.

    Returns:
        ``(*B, T, p)``.

    >>> pi2_time_weights(torch.ones(1, 3, 1), torch.ones(1, 3, dtype=torch.bool))[..., 0]
    tensor([3., 2., 1.])
    """
    _check_credit(credit)
    m = mask.to(phi.dtype).unsqueeze(-1)  # (*B, H, T, 1)
    count = m.sum(-3)  # (*B, T, 1)
    act = (phi.abs() * m).sum(-3) / count.clamp_min(1)  # (*B, T, p)
    if credit != "episode":
        return act
    T = phi.shape[-2]
    steps_left = torch.arange(T, 0, -1, dtype=phi.dtype, device=phi.device)  # T - t
    return steps_left[:, None] * act


def pi2_time_average(steps: Tensor, w: Tensor) -> Tensor:
    """``dTheta[:, j] = sum_t w_{t,j} dTheta_t[:, j] / sum_t w_{t,j}`` (Theodorou et al. 2010,
    Table 2, the time-averaged update per parameter). A column with zero total weight (a
    feature never active) gets no update.

    Args:
        steps: ``(*B, T, d, p)`` from :func:`pi2_step_updates`; w: ``(*B, T, p)`` from
            :func:`pi2_time_weights`.

    Returns:
        ``(*B, d, p)``.

    >>> pi2_time_average(torch.tensor([[[1.0]], [[3.0]]]), torch.tensor([[1.0], [3.0]]))
    tensor([[2.5000]])
    """
    total = w.sum(-2)  # (*B, p)
    wn = w / torch.where(total > 0, total, torch.ones_like(total)).unsqueeze(-2)  # 0 columns stay 0
    return torch.einsum("...tdp,...tp->...dp", steps, wn)


def pi2_averaged_probabilities(P: Tensor, w: Tensor) -> Tensor:
    """Each rollout's probability averaged over the steps, ``Pbar_k = sum_t v_t P_{t,k} /
    sum_t v_t`` with ``v_t = sum_j w_{t,j}`` (Stulp & Sigaud 2012, Sec. 3: the per-step
    covariances are averaged over time with the mean update's temporal weights, and the
    per-step covariance is linear in ``P_t``, so averaging ``P`` first is the same). With
    normalised time features ``v_t`` is ``T - t`` under ``credit="episode"`` and 1 under
    the per-step credits.

    Args:
        P: ``(*B, H, T)`` from :func:`pi2_probabilities`; w: ``(*B, T, p)`` from
            :func:`pi2_time_weights`.

    Returns:
        ``(*B, H)``, summing to 1 (a learner whose steps all have zero weight: uniform over
        the first step, ``P_{1,k}``).

    >>> P = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # rollout 0 best at step 0, rollout 1 at step 1
    >>> pi2_averaged_probabilities(P, torch.tensor([[3.0], [1.0]]))
    tensor([0.7500, 0.2500])
    """
    v = w.sum(-1)  # (*B, T)
    total = v.sum(-1, keepdim=True)
    avg = (P * v.unsqueeze(-2)).sum(-1) / torch.where(total > 0, total, torch.ones_like(total))
    return torch.where(total > 0, avg, P[..., 0])


def pi2_covariance(eps: Tensor, P1: Tensor, floor: float) -> Tensor:
    """PI^2-CMA's covariances ``Sigma_i = sum_k P_k e_{k,i} e_{k,i}^T + f I`` (Stulp &
    Sigaud 2012, Sec. 3, "covariance matrix adaptation"), ``e_{k,i}`` row ``i`` of ``E_k``,
    the deviation from the mean the rollouts were drawn from, and ``P_k`` the rollouts'
    probabilities (the paper's: averaged over the steps, :func:`pi2_averaged_probabilities`;
    or the first step's). Symmetrised, then floored by
    :func:`~torch_pepper.functional.floor_covariance` (``f = floor``, raised only where the
    dtype loses it): every eigenvalue is at least ``floor``.

    Args:
        eps: ``(*B, H, d, p)``; P1: ``(*B, H)``, summing to 1.

    Returns:
        ``(*B, d, p, p)``: one ``p x p`` covariance per action dimension.

    >>> pi2_covariance(torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]]), torch.tensor([0.5, 0.5]), 0.0)
    tensor([[[0.5000, 0.0000],
             [0.0000, 2.0000]]])
    """
    S = torch.einsum("...h,...hdp,...hdq->...dpq", P1.to(eps.dtype), eps, eps)
    return floor_covariance(0.5 * (S + S.transpose(-1, -2)), floor)
