"""EM policy searches (PePPER, PoWER) in ask/tell form: a policy, its loss and a generator."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .base import Search

__all__ = ["EMSearch", "PePPERSearch"]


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
            exploration cancels from the mean step. Pass the loss ``mirrored=True`` as well
            where it uses the pairs (:class:`~torch_pepper.PePPERLoss`'s step-size adaptation).
    """

    def __init__(self, policy, loss, *, rollouts: int, generator: torch.Generator, mirrored: bool = False) -> None:
        self.policy, self.loss, self.rollouts, self.generator = policy, loss, int(rollouts), generator
        self.mirrored = bool(mirrored)

    def ask(self) -> Tensor:
        with torch.no_grad():
            if not self.mirrored:
                return self.policy.sample_theta(self.rollouts, self.generator)
            m = (self.rollouts + 1) // 2
            theta = self.policy.sample_theta(m, self.generator)  # (*B, m, d, p)
            mean = self.policy.M.detach().unsqueeze(-3)
            return torch.cat([theta, 2 * mean - theta[..., : self.rollouts - m, :, :]], dim=-3)

    def tell(self, td: TensorDictBase):
        return self.loss.em_step(td)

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
