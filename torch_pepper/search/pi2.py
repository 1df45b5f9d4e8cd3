"""PI^2 with covariance matrix adaptation (Theodorou, Buchli & Schaal 2010; Stulp & Sigaud
2012) in ask/tell form: :class:`PI2Search`. The work is done in its update (what
:meth:`PI2Search.tell` runs), six lines over :mod:`torch_pepper.functional.pi2`."""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import torch
from tensordict import TensorDictBase
from torch import Tensor

from ..functional import pi2, valid_mask
from .base import SearchSettings
from .gaussian import GaussianSearch, check_eliteness

__all__ = ["PI2Options", "PI2Search", "PI2_COVARIANCES", "PI2_CREDITS", "build_pi2"]


def _factor(cov: Tensor) -> Tensor:
    """``L`` with ``L L^T = cov`` ``(..., p, p)``: Cholesky, or ``Q sqrt(Lambda)`` from an
    eigendecomposition where the factorisation fails (eigenvalues clamped at 0)."""
    L, info = torch.linalg.cholesky_ex(cov)
    bad = info != 0
    if bad.any():
        lam, Q = torch.linalg.eigh(cov)
        L = torch.where(bad[..., None, None], Q * lam.clamp_min(0).sqrt().unsqueeze(-2), L)
    return L


class PI2Search(GaussianSearch):
    """PI^2-CMA: ``H`` rollouts ``Theta_k = M + E_k``, each row ``i`` of ``E_k`` drawn from
    ``N(0, Sigma_i)`` and held for the episode; per-step costs and probabilities, the
    exploration projected on each step's features and averaged over time
    (:mod:`torch_pepper.functional.pi2`), ``*B`` learners at once.

    :meth:`tell` needs the steps: ``"features"`` ``[*B, H, T, p]``, ``("next", "reward")``
    ``[*B, H, T, 1]`` and, if the episodes can end early, ``("next", "done")``. Every rollout
    is weighted (PI^2 has no elites).

    Args:
        mean0: ``(*B, d, p)``. init_variance: ``s0``, every ``Sigma_i = s0 I`` at the start.
        rollouts: ``H``. credit: ``"episode"`` (cost-to-go, the papers'), or for tasks whose
            step reward depends on that step's action alone ``"step"`` (each step's own cost)
            or ``"features"`` (the feature credit), see
            :func:`~torch_pepper.functional.pi2_costs`.
        covariance: the probabilities the covariance is estimated with: ``"average"`` (the
            paper's temporal average, :func:`~torch_pepper.functional.pi2_averaged_probabilities`)
            or ``"first"`` (the first step's).
        eliteness: ``h``, the paper's 10. variance_floor: lower bound of every eigenvalue
            of the covariances. seed: of the generator that draws the exploration.

    Attributes:
        cov: ``(*B, d, p, p)``, each row's exploration covariance ``Sigma_i``.
    """

    label = "PI^2"
    state_fields = ("cov",)

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, credit: str = "episode",
                 covariance: str = "average", eliteness: float = 10.0, variance_floor: float = 1e-6,
                 seed: int = 0) -> None:
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, seed=seed)
        self.eliteness = check_eliteness(eliteness)
        if credit not in ("episode", "features", "step"):
            raise ValueError(f"credit must be 'episode', 'features' or 'step', got {credit!r}")
        if covariance not in ("average", "first"):
            raise ValueError(f"covariance must be 'average' or 'first', got {covariance!r}")
        self.covariance, self.credit, self.floor = covariance, credit, float(variance_floor)
        p = mean0.shape[-1]
        eye = torch.eye(p, dtype=mean0.dtype, device=mean0.device)
        self.cov = (float(init_variance) * eye).expand(*mean0.shape, p).clone()  # (*B, d, p, p)
        self._L = _factor(self.cov)

    def _sample(self) -> tuple[Tensor, Tensor]:
        """The rollouts and their exploration ``E_k`` ``(*B, H, d, p)``."""
        eps = torch.einsum("...dpq,...hdq->...hdp", self._L, self.draw())  # row i ~ N(0, Sigma_i)
        return self._mean.unsqueeze(-3) + eps, eps

    def _steps(self, td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """``r`` ``(*B, H, T)``, ``phi`` ``(*B, H, T, p)`` (0 on masked steps) and the mask."""
        lead, p = tuple(self._mean.shape[:-2]), self._mean.shape[-1]
        nb = len(lead)
        if td.batch_dims != nb + 2 or tuple(td.batch_size[: nb + 1]) != (*lead, self.rollouts):
            raise ValueError(f"the rollouts have batch {tuple(td.batch_size)}; PI^2 expects "
                             f"[*B, H, T] = [{', '.join(map(str, (*lead, self.rollouts)))}, T]")
        phi = td.get("features", None)
        if phi is None:
            raise ValueError("PI^2 needs each step's features: the rollout TensorDict has no 'features' entry "
                             f"[*B, H, T, p={p}] (the env must record phi_t, e.g. through TimeFeatures)")
        if tuple(phi.shape) != (*td.batch_size, p):
            raise ValueError(f"features have shape {tuple(phi.shape)}; expected [*B, H, T, p={p}]")
        dtype, device = self._mean.dtype, self._mean.device
        r = td.get(("next", "reward")).to(dtype=dtype, device=device).reshape(td.batch_size)
        done = td.get(("next", "done"), None)
        mask = (torch.ones_like(r, dtype=torch.bool) if done is None
                else valid_mask(done.to(device).reshape(td.batch_size)))
        r = torch.where(mask, r, torch.zeros_like(r))
        if not torch.isfinite(r).all():
            raise ValueError("rewards contain NaN or infinite values: the rollout data is broken")
        phi = torch.where(mask.unsqueeze(-1), phi.to(dtype=dtype, device=device), torch.zeros((), dtype=dtype,
                                                                                                device=device))
        if not torch.isfinite(phi).all():
            raise ValueError("features contain NaN or infinite values: the rollout data is broken")
        return r, phi, mask

    def _update(self, td: TensorDictBase, eps: Tensor) -> None:
        r, phi, mask = self._steps(td)
        S = pi2.pi2_costs(r, phi, mask, self.credit)  # (*B, H, T)
        P = pi2.pi2_probabilities(S, mask, self.eliteness)  # (*B, H, T)
        steps = pi2.pi2_step_updates(eps, phi, P)  # (*B, T, d, p)
        w = pi2.pi2_time_weights(phi, mask, self.credit)  # (*B, T, p)
        self._mean = self._mean + pi2.pi2_time_average(steps, w)
        # the first step's probabilities: every rollout is valid there (valid_mask)
        Pk = pi2.pi2_averaged_probabilities(P, w) if self.covariance == "average" else P[..., 0]
        self.cov = pi2.pi2_covariance(eps, Pk, self.floor)
        self._L = _factor(self.cov)

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self._L = _factor(self.cov)


#: PI^2's credit for each task credit: on a task whose step reward depends on that step's
#: action alone (``"features"``), each step's own cost (``"step"``), the stronger of the two
#: on the arm at every initial variance (docs/design.md section 7).
PI2_CREDITS = MappingProxyType({"features": "step"})
#: PI^2's covariance for each of its credits: the paper's temporal average where every step's
#: probability rests on that step's own cost, the first step's (the whole episode's
#: cost-to-go) under episode credit; each the stronger where measured (docs/design.md section 7).
PI2_COVARIANCES = MappingProxyType({"episode": "first", "features": "average", "step": "average"})


@dataclass(frozen=True)
class PI2Options:
    """PI^2's options: the task's ``credit`` (mapped by :data:`PI2_CREDITS`) and
    ``variance_floor``."""

    credit: str = "episode"
    variance_floor: float = 1e-6


def build_pi2(s: SearchSettings, o: PI2Options) -> PI2Search:
    """PI^2-CMA with its paper's eliteness h = 10 over all rollouts, credited as
    :data:`PI2_CREDITS` says, its covariance as :data:`PI2_COVARIANCES` says (``elites`` does
    not apply)."""
    credit = PI2_CREDITS.get(o.credit, o.credit)
    return PI2Search(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, credit=credit,
                     covariance=PI2_COVARIANCES.get(credit, "average"), variance_floor=o.variance_floor,
                     seed=s.seed)
