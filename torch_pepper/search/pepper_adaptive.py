"""``pepper-adaptive``, the recommended algorithm (beyond the thesis; measured in
docs/peers.md): PePPER (diagonal) with REPS weighting of every rollout, the exploration
measured from the old mean, mirrored rollouts and cumulative step-size adaptation.
Its options and their defaults: :class:`AdaptiveOptions`."""

from __future__ import annotations

from dataclasses import dataclass

from ..modules.policies import PePPERPolicy
from ..objectives import PePPERLoss
from .base import SearchSettings
from .em import PePPERSearch, generator, policy_kwargs, started

__all__ = ["ADAPTIVE_CENTRE", "ADAPTIVE_EPSILON", "ADAPTIVE_MIRRORED", "AdaptiveOptions", "build_pepper_adaptive"]

#: The REPS KL bound.
ADAPTIVE_EPSILON = 1.0
#: The old mean's share of the point the exploration is measured from: 1, the mean the
#: rollouts were drawn around (as CMA-ES's rank-mu update). Only there is the residuals'
#: scatter unbiased under random selection, which the step-size adaptation presumes.
ADAPTIVE_CENTRE = 1.0
#: Mirrored pairs ``M +- X``: within a pair the part of the returns linear in the
#: exploration cancels from the mean step (:func:`~torch_pepper.functional.mirrored_pairing`).
ADAPTIVE_MIRRORED = True


@dataclass(frozen=True)
class AdaptiveOptions:
    """``pepper-adaptive``'s options (``elites`` and ``temperature`` do not apply: REPS weighs
    every rollout by its return).

    Attributes:
        latent_dim: ``n`` or ``"auto"``.
        credit: how REPS credits a rollout's steps: ``"episode"``, or ``"features"`` for tasks
            whose step reward depends on that step's action alone.
        space: ``"action"`` or ``"parameter"`` (see :class:`~torch_pepper.PePPERLoss`).
        variance_floor: lower bound of every exploration variance.
        epsilon: the REPS KL bound.
        exploration_centre: the old mean's share ``c`` of ``(1 - c) M' + c M_old``.
        mirrored: draw the rollouts in mirrored pairs (:class:`~torch_pepper.search.EMSearch`).
        step_size: ``"csa"`` (cumulative step-size adaptation) or None (EM alone).
    """

    latent_dim: int | str = 1
    credit: str = "episode"
    space: str = "action"
    variance_floor: float = 1e-6
    epsilon: float = ADAPTIVE_EPSILON
    exploration_centre: float = ADAPTIVE_CENTRE
    mirrored: bool = ADAPTIVE_MIRRORED
    step_size: str | None = "csa"


def build_pepper_adaptive(s: SearchSettings, o: AdaptiveOptions) -> PePPERSearch:
    """The search of ``pepper-adaptive`` for the shared settings ``s`` and options ``o``."""
    g = generator(s)
    policy = PePPERPolicy(latent_dim=o.latent_dim, noise="diagonal", generator=g, **policy_kwargs(s))
    loss = PePPERLoss(policy, elites=None, weighting="reps", epsilon=o.epsilon, credit=o.credit,
                      exploration_centre=o.exploration_centre, step_size=o.step_size,
                      variance_floor=o.variance_floor, generator=g, space=o.space)
    return started(PePPERSearch(policy, loss, rollouts=s.rollouts, generator=g, mirrored=o.mirrored), s)
