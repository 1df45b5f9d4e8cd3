"""EM policy searches (PePPER, PoWER) in ask/tell form: a policy, its loss and a generator;
their options (:class:`PoWEROptions`, :class:`PePPEROptions`) and builders."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .. import functional as F
from ..modules.policies import PePPERPolicy, PoWERPolicy
from ..objectives import PePPERLoss, PoWERLoss
from .base import Search, SearchSettings

__all__ = ["EMSearch", "PePPEROptions", "PePPERSearch", "PoWEROptions", "build_pepper", "build_power"]


class EMSearch(Search):
    """An EM policy search: a policy, its loss, and the generator that draws exploration.

    Args:
        policy: :class:`~torch_pepper.PePPERPolicy` or :class:`~torch_pepper.PoWERPolicy`.
        loss: the matching :class:`~torch_pepper.PePPERLoss` / :class:`~torch_pepper.PoWERLoss`.
        rollouts: ``H`` per iteration.
        generator: draws the exploration.
        mirrored: draw ``m = ceil(H / 2)`` explorations and play each twice, ``Theta = M +- X``
            (mirrored sampling, Brockhoff et al. 2010): rollout ``m + i`` is rollout ``i``
            mirrored through the mean (an odd ``H`` plays the last draw once). Every rollout
            keeps its distribution; within a pair the part of the returns linear in the
            exploration cancels from the mean step. :meth:`tell` hands the loss the pairs
            (:attr:`pairing`), which :class:`~torch_pepper.PePPERLoss`'s step-size adaptation uses.
    """

    def __init__(self, policy, loss, *, rollouts: int, generator: torch.Generator, mirrored: bool = False) -> None:
        self.policy, self.loss, self.rollouts, self.generator = policy, loss, int(rollouts), generator
        self.mirrored = bool(mirrored)
        #: ``(ceil(H / 2), H)``: which draw each rollout is, and its sign (None: independent draws)
        self.pairing = F.mirrored_pairing(torch.arange(self.rollouts), self.rollouts) if self.mirrored else None

    def ask(self) -> Tensor:
        with torch.no_grad():
            if not self.mirrored:
                return self.policy.sample_theta(self.rollouts, self.generator)
            m = (self.rollouts + 1) // 2
            theta = self.policy.sample_theta(m, self.generator)  # (*B, m, d, p)
            mean = self.policy.M.detach().unsqueeze(-3)
            return torch.cat([theta, 2 * mean - theta[..., : self.rollouts - m, :, :]], dim=-3)

    def tell(self, td: TensorDictBase):
        if self.pairing is None:
            return self.loss.em_step(td)
        return self.loss.em_step(td, pairing=self.pairing)

    @property
    def mean(self) -> Tensor:
        return self.policy.M.detach()

    def state_dict(self) -> dict:
        state = {"policy": self.policy.state_dict(), "generator": self.generator.get_state()}
        path = getattr(self.loss, "step_path", None)
        if path is not None:  # CSA's evolution path (PePPERLoss(step_size="csa"))
            state["step_path"] = path.clone()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.generator.set_state(state["generator"])
        if "step_path" in state:
            self.loss.step_path = state["step_path"].clone()


class PePPERSearch(EMSearch):
    """:class:`EMSearch` over a :class:`~torch_pepper.PePPERPolicy`: its exploration has a
    latent subspace, spanned by the columns of ``W`` (``(*B, d, n)``)."""

    @property
    def latent_dims(self) -> Tensor:
        """``(*B,)``: the non-zero columns of ``W`` per learner."""
        return self.policy.active_latent_dims

    @property
    def principal_direction(self) -> Tensor:
        """``(*B, d)``: ``W``'s first column."""
        return self.policy.W.detach()[..., :, 0]


@dataclass(frozen=True)
class PoWEROptions:
    """The options of the EM searches (PoWER; PePPER adds its own).

    Attributes:
        weighting: ``"topk"`` (the thesis: the ``k`` best by reward-to-go; rewards ``>= 0``
            or through ``temperature``) or ``"reps"`` (episode-based REPS under the KL bound
            ``epsilon``: returns of any sign and scale).
        temperature: ``lambda`` of the reward transform ``exp(-lambda cost)``, None if the
            rewards are already ``>= 0``.
        epsilon: the REPS KL bound of ``weighting="reps"``.
        credit: how REPS credits a rollout's steps, ``"episode"`` or ``"features"``.
        space: where the update fits the exploration, ``"action"`` (the thesis's) or
            ``"parameter"`` (each rollout's ``Theta``).
        variance_floor: lower bound of every exploration variance after an update.

    The loss checks each value (:class:`~torch_pepper.objectives.base._EMLoss`).
    """

    weighting: str = "topk"
    temperature: float | None = None
    epsilon: float = 1.0
    credit: str = "episode"
    space: str = "action"
    variance_floor: float = 1e-6


@dataclass(frozen=True)
class PePPEROptions(PoWEROptions):
    """:class:`PoWEROptions` and PePPER's ``latent_dim`` (``n`` or ``"auto"``) and ``estep``
    (``"new-mean"`` or ``"old-mean"``)."""

    latent_dim: int | str = 1
    estep: str = "new-mean"


def policy_kwargs(s: SearchSettings) -> dict:
    """The policy keywords of the shared settings."""
    return dict(action_dim=s.action_dim, feature_dim=s.feature_dim, init_variance=s.init_variance,
                batch_shape=s.batch_shape, dtype=s.dtype, device=s.device)


def generator(s: SearchSettings) -> torch.Generator:
    """The search's generator, seeded ``s.seed``."""
    return torch.Generator(device=s.device or "cpu").manual_seed(s.seed)


def started(search: EMSearch, s: SearchSettings) -> EMSearch:
    """``search`` with its mean set to ``s.initial_mean()``."""
    with torch.no_grad():
        search.policy.M.copy_(s.initial_mean())
    return search


def _weighting(s: SearchSettings, o: PoWEROptions) -> dict:
    """The loss's weighting keywords: top-k (default ``k = H / 2``, the thesis arm's 25 of 50)
    or REPS (default: every rollout)."""
    if o.weighting == "reps":
        return dict(elites=s.elites, weighting="reps", epsilon=o.epsilon, credit=o.credit, temperature=o.temperature,
                    space=o.space)
    return dict(elites=s.elites_or(max(1, s.rollouts // 2)), weighting=o.weighting, temperature=o.temperature,
                space=o.space)


def build_pepper(s: SearchSettings, o: PePPEROptions, *, noise: str) -> PePPERSearch:
    """PePPER (Alg. 1 ``noise="isotropic"``, Alg. 2 ``"diagonal"``)."""
    g = generator(s)
    policy = PePPERPolicy(latent_dim=o.latent_dim, noise=noise, generator=g, **policy_kwargs(s))
    loss = PePPERLoss(policy, estep=o.estep, generator=g, variance_floor=o.variance_floor, **_weighting(s, o))
    return started(PePPERSearch(policy, loss, rollouts=s.rollouts, generator=g), s)


def build_power(s: SearchSettings, o: PoWEROptions, *, covariance: str) -> EMSearch:
    """PoWER with the given exploration covariance."""
    policy = PoWERPolicy(covariance=covariance, **policy_kwargs(s))
    loss = PoWERLoss(policy, variance_floor=o.variance_floor, **_weighting(s, o))
    return started(EMSearch(policy, loss, rollouts=s.rollouts, generator=generator(s)), s)
