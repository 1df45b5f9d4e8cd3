"""How a rollout batch becomes EM weights: the rollout weighting (top-k / REPS) and the REPS
credit (episode / features), one small class each, chosen once by :func:`make_weighting`.

Every weighting maps the rewards ``r`` ``(*B, H, T)`` (valid steps ``mask``), the features
``phi`` ``(*B, H, T, p)`` and the number ``k`` of rollouts to keep to :class:`Weights`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import functional as F
from ..names import WEIGHTINGS

__all__ = ["Weights", "RolloutWeighting", "TopK", "REPS", "EpisodeCredit", "FeatureCredit", "make_weighting"]

Pick = Callable[[Tensor], Tensor]  # (*B, H, ...) -> (*B, k, ...): the selected rollouts


@dataclass
class Weights:
    """``idx``: ``(*B, k)`` the selected rollouts; ``Q``: ``(*B, k, T)`` each of their steps'
    weight (0 on masked steps); ``rollout_weight``: ``(*B, k)`` each selected rollout's weight
    (PoWER's ``R_h`` in 2.17); ``returns``: ``(*B, H)`` every rollout's total return, for
    diagnostics (after the reward transform; signed under REPS)."""

    idx: Tensor
    Q: Tensor
    rollout_weight: Tensor
    returns: Tensor


class RolloutWeighting:
    """Base class: ``weighting(r, phi, mask, k, batch_dims) -> Weights``."""

    def __call__(self, r: Tensor, phi: Tensor, mask: Tensor, k: int, batch_dims: int) -> Weights:
        raise NotImplementedError


class TopK(RolloutWeighting):
    """The thesis's weighting: the ``k`` best rollouts by total return ``Q_1``, each step
    weighted by its reward-to-go ``Q_t`` (2.16).

    ``temperature``: if given, ``lambda`` of the exponential transform (2.13) applied first
    (:func:`~torch_pepper.functional.exp_reward`; the rewards are then signed). The rewards
    are then put in a safe scale (:func:`~torch_pepper.functional.reward_scale`, an exact
    power of two, 1 for ordinary rewards): the update is invariant to it, and float32
    rewards near the dtype's limits do not overflow or underflow the weighted sums.
    """

    def __init__(self, temperature: float | None) -> None:
        self.temperature = temperature

    def __call__(self, r, phi, mask, k, batch_dims):
        if self.temperature is not None:
            # masked steps take the smallest valid reward: they cannot set the max (and drop out)
            fill = torch.where(mask, r, torch.full_like(r, float("inf"))).amin()
            r = F.exp_reward(torch.where(mask, r, fill), self.temperature)
        valid_r = torch.where(mask, r, torch.zeros_like(r))
        F.check_rewards(valid_r)
        f = F.reward_scale(valid_r)  # (*B, 1, 1), a power of two
        scaled = bool((f != 1).any())
        if scaled:
            r = r * f * f
        Q = F.reward_to_go(r, mask)  # (2.16): (*B, H, T)
        ranking = Q[..., 0]  # total returns Q_1, in the safe scale: (*B, H)
        returns = ranking / f[..., 0] / f[..., 0] if scaled else ranking
        idx = F.select_elites(ranking, k)  # (*B, k)
        pick = lambda x: F.gather_rollouts(x, idx, batch_dims)  # noqa: E731
        return Weights(idx=idx, Q=pick(Q), rollout_weight=pick(ranking), returns=returns)


class EpisodeCredit:
    """REPS credit for tasks with dynamics: every step of rollout ``h`` carries the REPS weight
    of its return ``R_h``."""

    def __call__(self, r: Tensor, phi: Tensor, mask: Tensor, returns: Tensor, pick: Pick,
                 epsilon: float) -> tuple[Tensor, Tensor]:
        R = F.reps_weights(pick(returns), epsilon)  # (*B, k)
        return R.unsqueeze(-1) * pick(mask).to(R.dtype), R  # (*B, k, T), (*B, k)


class FeatureCredit(EpisodeCredit):
    """REPS credit for tasks without dynamics (a step's reward depends on that step's action
    alone, beyond the thesis): each step ``t`` is its own REPS problem over the rollouts, with
    credit ``sum_s cos(phi_s, phi_t) r_s`` (:func:`~torch_pepper.functional.feature_credit`),
    its weights normalised to sum 1 at every step; a rollout's weight is then the sum of its
    steps' weights."""

    def __call__(self, r, phi, mask, returns, pick, epsilon):
        valid = pick(mask).transpose(-1, -2)  # (*B, T, k)
        some = valid.any(-1, keepdim=True)  # steps no kept rollout reached get no weight
        C = pick(F.feature_credit(r, phi, mask)).transpose(-1, -2)  # (*B, T, k)
        full = bool(valid.all())  # the unmasked REPS is cheaper
        Q = F.reps_weights(C, epsilon, mask=None if full else valid | ~some) * some
        Q = (Q / Q.sum(-1, keepdim=True).clamp_min(torch.finfo(Q.dtype).tiny)).transpose(-1, -2)
        return Q, Q.sum(-1)  # (*B, k, T), (*B, k)


class REPS(RolloutWeighting):
    """Episode-based REPS: the kept rollouts (by signed return) weighted by ``exp(R_h / eta)``,
    ``eta`` from the dual of ``KL <= epsilon``
    (:func:`~torch_pepper.functional.reps_temperature`), credited by ``credit``."""

    def __init__(self, epsilon: float, credit: EpisodeCredit) -> None:
        self.epsilon, self.credit = float(epsilon), credit

    def __call__(self, r, phi, mask, k, batch_dims):
        valid_r = torch.where(mask, r, torch.zeros_like(r))
        if not torch.isfinite(valid_r).all():
            raise ValueError("reward contains NaN or infinite values: the rollout data is broken")
        returns = valid_r.sum(-1)  # signed returns: (*B, H)
        idx = F.select_elites(returns, k)
        pick = lambda x: F.gather_rollouts(x, idx, batch_dims)  # noqa: E731
        Q, R = self.credit(r, phi, mask, returns, pick, self.epsilon)
        return Weights(idx=idx, Q=Q, rollout_weight=R, returns=returns)


_CREDITS = {"episode": EpisodeCredit, "features": FeatureCredit}


def make_weighting(weighting: str, *, temperature: float | None, epsilon: float, credit: str) -> RolloutWeighting:
    """The weighting for the losses' strings: ``weighting="topk"|"reps"``,
    ``credit="episode"|"features"`` (features only with REPS).

    >>> type(make_weighting("reps", temperature=None, epsilon=1.0, credit="features").credit).__name__
    'FeatureCredit'
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {', '.join(WEIGHTINGS)}, got {weighting!r}")
    if weighting == "reps" and temperature is not None:
        raise ValueError("REPS chooses its own temperature: pass temperature=None with weighting='reps', or "
                         "weighting='topk' to use the exponential transform exp(lambda r)")
    if not (epsilon > 0 and epsilon < float("inf")):
        raise ValueError(f"the REPS KL bound epsilon must be a positive number, got {epsilon}")
    if credit not in _CREDITS:
        raise ValueError(f"credit must be 'episode' or 'features', got {credit!r}")
    if weighting == "topk":
        if credit != "episode":
            raise ValueError("credit='features' is a REPS weighting: pass weighting='reps' with it")
        return TopK(temperature)
    return REPS(epsilon, _CREDITS[credit]())
