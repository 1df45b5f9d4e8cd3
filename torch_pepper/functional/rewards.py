"""Rewards and their weights: checks, masks, reward-to-go (2.16), the exponential transform
(2.13), a safe scale, elite selection and feature credit."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "check_episode_starts",
    "check_rewards",
    "valid_mask",
    "reward_to_go",
    "exp_reward",
    "reward_scale",
    "select_elites",
    "gather_rollouts",
    "feature_credit",
    "effective_sample_size",
]


def check_rewards(r: Tensor, name: str = "reward") -> None:
    """Raise a ``ValueError`` unless ``r`` is finite and non-negative (EM's improper probabilities).

    The message for negative rewards names both remedies: REPS weighting (signed returns of
    any scale) and the exponential transform (a temperature matched to the cost scale).

    >>> check_rewards(torch.tensor([-1.0]))
    Traceback (most recent call last):
    ...
    ValueError: reward has negative entries (min -1.0): top-k EM needs rewards >= 0 ...
    """
    if not torch.isfinite(r).all():
        bad = "NaN" if torch.isnan(r).any() else "infinite"
        raise ValueError(
            f"{name} contains {bad} values: the rollout data is broken (check the environment, "
            "or pass costs through a reward transform such as exp_reward)"
        )
    if (r < 0).any():
        raise ValueError(
            f"{name} has negative entries (min {r.min().item():.4g}): top-k EM needs rewards >= 0 "
            "('improper probabilities'). For signed rewards either use REPS weighting "
            "(weighting='reps', the default of torch_pepper.train): it takes returns of any sign "
            "and scale and chooses its own temperature each update; or the thesis's exponential "
            "transform exp(lambda * reward) (temperature=lambda, Eq. 2.13), which needs a lambda "
            "matched to the scale of the costs"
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


def reward_scale(r: Tensor, dims: tuple[int, ...] = (-2, -1), *, headroom: int = 64) -> Tensor:
    """A power of two ``f`` per learner such that ``r * f * f`` has its largest entry in
    ``[0.5, 2)`` -- or ``f = 1`` while that entry lies within ``2^+-headroom``.

    Every EM update is invariant to scaling one learner's rewards by a positive number, and
    a power of two scales IEEE floats exactly (for normal numbers): the scaled update is the
    same, bit for bit, but rewards near the dtype's limits (float32 rewards ~1e38, whose
    reward-to-go overflows, or ~1e-40, whose weighted sums underflow) do not turn the
    update into NaN. The scale is ``f^2``, applied as two multiplications because ``f^2``
    itself may not be representable. Within ``2^+-headroom`` (float32 keeps ample range for
    the weighted sums there) nothing is scaled, so ordinary runs are untouched.

    Args:
        r: ``(*B, H, T)`` rewards ``>= 0``.
        dims: the dims one learner's samples span.

    Returns:
        ``f``: like ``r`` with ``dims`` kept as size 1 (an exact power of two).

    >>> r = torch.tensor([[1e38, 3e37]])
    >>> f = reward_scale(r, dims=(-1,))
    >>> (r * f * f).amax().item() < 2, reward_scale(torch.tensor([[3.0]]), dims=(-1,)).item()
    (True, 1.0)
    """
    top = r.amax(dim=dims, keepdim=True)
    _, e = torch.frexp(top)  # top = m 2^e, m in [0.5, 1)
    half = torch.where(e.abs() > headroom, torch.div(e, 2, rounding_mode="floor"), torch.zeros_like(e))
    return torch.ldexp(torch.ones_like(top), -half)  # 2^-floor(e/2): f^2 top in [0.5, 2)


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


def _total_weight(Q: Tensor) -> Tensor:
    total = Q.sum(-1)  # (*B,)
    if (total <= 0).any():
        raise ValueError(
            "all weights are zero for at least one learner (every selected reward is 0): "
            "the rewards underflowed or the task gave nothing; use a reward transform with a "
            "smaller temperature, or a cost through exp_reward, which cannot underflow"
        )
    return total


def check_episode_starts(is_init: Tensor, key="is_init") -> None:
    """Raise a ``ValueError`` unless every row starts an episode.

    Args:
        is_init: ``(*R, L)`` bool (or ``(*R, L, 1)``), True on an episode's first step.
        key: the name the message gives it.

    >>> check_episode_starts(torch.tensor([[True, False], [False, True]]))
    Traceback (most recent call last):
    ...
    ValueError: 1 of 2 rows of the batch do not start an episode ('is_init' is False at step 0) ...
    """
    if is_init.dim() >= 2 and is_init.shape[-1] == 1:
        is_init = is_init.squeeze(-1)
    late = ~is_init[..., 0].to(torch.bool)
    if bool(late.any()):
        raise ValueError(
            f"{int(late.sum())} of {late.numel()} rows of the batch do not start an episode "
            f"({key!r} is False at step 0): EM needs each row to start with an episode's first "
            "step. Collect with reset_at_each_iter=True and frames_per_batch = the env's batch "
            "numel x T (each row then starts an episode), and do not share the env with another "
            "collector or an evaluation"
        )
