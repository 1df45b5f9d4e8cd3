"""PePPER's EM loss (Alg. 1 and 2): ``em_step`` is the whole update: the four
closed-form steps of :mod:`torch_pepper.functional.pepper`, then the optional step controls."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from .. import functional as F
from ..modules.policies import PePPERPolicy
from .base import _EMLoss

__all__ = ["PePPERLoss"]


class PePPERLoss(_EMLoss):
    """PePPER's EM (Alg. 1 for an ``"isotropic"`` policy, Alg. 2 for ``"diagonal"``), with
    optional step controls beyond the thesis (docs/design.md section 4).

    :meth:`em_step` writes the closed-form update into the policy: M (3.16), the E-step (3.12,
    3.13), W (3.20), D (3.31) or ``sigma^2`` (3.23); feature directions that no weighted,
    valid sample excited keep their old mean. :meth:`forward` returns ``loss_em``, minus the
    weighted marginal log-likelihood in M plus the expected complete-data bound in W and D at
    the E-step statistics of the parameters that drew the batch, so that its gradient
    vanishes at :meth:`em_step`'s result.

    Args:
        policy: the :class:`~torch_pepper.PePPERPolicy` to update (``latent_dim="auto"``: its
            latent adapter prunes or grows a column after each update).
        estep: the E-step's mean, ``"new-mean"`` (at the point the exploration is measured
            from) or ``"old-mean"`` (at ``M_old``, the thesis's pseudo-code order).
        exploration_centre: ``c`` in ``[0, 1]``: W and D measure the exploration from
            ``(1 - c) M' + c M_old`` (0: the thesis's ``M'``; 1: the mean the rollouts were
            drawn around, as CMA-ES's rank-mu update).
        kl_bound: ``KL(new || old) <= epsilon`` nats per sample for the search distribution
            (:func:`~torch_pepper.functional.pepper_kl`), or None.
        entropy_loss: the most entropy, in nats per parameter, the exploration may lose per
            update, or None.
        step_size: ``"csa"``: cumulative step-size adaptation of ``W W^T + D`` after EM
            (:mod:`torch_pepper.functional.step_size`; :attr:`step_path` ``(*B, d, p)`` holds
            its path), or None. Excludes ``kl_bound`` and ``entropy_loss``.
        generator: draws a regrown latent column's signs and CSA's null directions.
        **kwargs: the weighting of :class:`~torch_pepper.objectives.base._EMLoss` (``elites``,
            ``weighting``, ``temperature``, ``epsilon``, ``credit``, ``space``,
            ``variance_floor``).

    Input: a TensorDict ``[*B, H, T]`` with ``"features"``, ``"action"``,
    ``("next", "reward")`` and optionally ``("next", "done")``, one episode per row.

    Raises:
        ValueError: a setting out of range, or rollout data with NaN or infinite values.
        RuntimeError: an update that would give non-finite parameters (nothing is written).

    >>> from torch_pepper import PePPERPolicy
    >>> pol = PePPERPolicy(action_dim=3, feature_dim=2, latent_dim=1)
    >>> loss = PePPERLoss(pol, elites=4)
    >>> td = TensorDict({"features": torch.rand(8, 5, 2), "action": torch.randn(8, 5, 3),
    ...                  ("next", "reward"): torch.rand(8, 5, 1)}, batch_size=[8, 5])
    >>> sorted(loss.em_step(td).keys())
    ['ess', 'exploration_variance', 'return_mean']
    """

    policy: PePPERPolicy

    def __init__(
        self,
        policy: PePPERPolicy,
        *,
        estep: str = "new-mean",
        exploration_centre: float = 0.0,
        kl_bound: float | None = None,
        entropy_loss: float | None = None,
        step_size: str | None = None,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> None:
        super().__init__(policy, **kwargs)
        if step_size not in (None, "csa"):
            raise ValueError(f"step_size must be None or 'csa', got {step_size!r}")
        if step_size is not None and (kl_bound is not None or entropy_loss is not None):
            raise ValueError("step_size='csa' rescales the exploration after the update, which would void kl_bound "
                             "and entropy_loss: choose one step control (step_size=None with the bounds)")
        self.step_size = step_size
        self.step_path: Tensor | None = None  # (*B, d, p): CSA's evolution path, zeros before the first update
        for name, bound in (("kl_bound", kl_bound), ("entropy_loss", entropy_loss)):
            if bound is not None and (isinstance(bound, bool) or not (bound > 0 and math.isfinite(bound))):
                raise ValueError(f"{name} must be a positive number (or None: no bound), got {bound!r}")
        self.kl_bound = None if kl_bound is None else float(kl_bound)
        self.entropy_loss = None if entropy_loss is None else float(entropy_loss)
        if estep not in ("new-mean", "old-mean"):
            raise ValueError(f"estep must be 'new-mean' or 'old-mean', got {estep!r}")
        if not 0.0 <= exploration_centre <= 1.0:
            raise ValueError(f"exploration_centre (the old mean's share) must be in [0, 1], got {exploration_centre}")
        self.estep, self.exploration_centre = estep, float(exploration_centre)
        self._estep_at_old_mean = estep == "old-mean"
        self.generator = generator

    def exploration_variance(self) -> Tensor:
        pol = self.policy
        return ((pol.W * pol.W).sum(-1) + pol.noise_diag).mean(-1)

    @torch.no_grad()
    def em_step(self, td: TensorDictBase, *, pairing: Tensor | None = None) -> TensorDict:
        """One closed-form EM update, written into the policy. Returns diagnostics ``[*B]``.

        Args:
            td: the rollouts ``[*B, H, T]``.
            pairing: ``(m, H)``, for rollouts drawn in mirrored pairs: entry ``(i, h)`` is
                ``+1`` if rollout ``h`` is ``M + X_i``, ``-1`` if it is ``M - X_i``, else 0
                (:attr:`~torch_pepper.search.EMSearch.pairing`); the step-size adaptation then
                measures the mean step against the pairs' own null. None: independent rollouts.

        Nothing is written when it raises: every value is computed and checked first.
        """
        pol, batch = self.policy, self.prepare(td)
        a, phi, Q = batch.a, batch.phi, batch.Q
        M_old, W_old, D_old = pol.M.detach(), pol.W.detach(), pol.D.detach()
        M = F.mean_update(a, phi, Q, M_old)  # (3.16); unexcited directions keep M_old
        c = self.exploration_centre
        centre = M if c == 0 else (1 - c) * M + c * M_old  # where W and D measure exploration from
        M_e = M_old if self._estep_at_old_mean else centre  # the E-step's mean
        Ez, C = F.pepper_e_step(a - phi @ M_e.transpose(-1, -2), W_old, D_old)  # (3.12, 3.13)
        r = a - phi @ centre.transpose(-1, -2)
        w, phi_sq = F.feature_weights(Q, phi)
        S_rr, S_rz, S_zz = F.latent_moments(r, Ez, C, w, phi_sq)
        W = F.pepper_w_update(S_rz, S_zz)  # (3.20)
        D = F.pepper_noise_update(
            S_rr, S_rz, S_zz, Q, W, isotropic=pol.isotropic, floor=self.variance_floor
        )  # (3.31) / (3.23)
        path = None
        if self.step_size == "csa":
            W, D, path = self._adapted_scale(batch, M - M_old, W, D, W_old, D_old, pairing)
        M, W, D = self._bounded(batch, (M, W, D), (M_old, W_old, D_old))
        self._check_update(M=M, W=W, D=D, step_path=path)
        self._remember(batch, (M_e, W_old, D_old, centre))
        if path is not None:
            self.step_path = path
        pol.M.copy_(M)
        pol.W.copy_(W)
        pol.D.copy_(D)
        diagnostics = self._diagnostics(batch)
        if pol.latent_adapter is not None:  # latent_dim="auto": prune or grow one column
            W, D = pol.latent_adapter(pol.W.detach(), pol.D.detach(), self.generator)
            pol.W.copy_(W)
            pol.D.copy_(D)
        return TensorDict(diagnostics, batch_size=pol.batch_shape)

    def _adapted_scale(self, batch, dM: Tensor, W: Tensor, D: Tensor, W_old: Tensor, D_old: Tensor,
                       pairing: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """CSA: ``W, D`` scaled by the path's verdict on the mean step ``dM``, and the new path."""
        k = batch.rollout_weight.shape[-1]
        if pairing is not None:
            kept = pairing.to(batch.idx.device).T[batch.idx].transpose(-1, -2).contiguous()  # (*B, m, k)
            V, scale = F.mirrored_mean_step_null(batch.phi, batch.Q, k, kept)
            Z = F.whitened_mean_step(dM, W_old, D_old, V, scale=scale, generator=self.generator)
        else:
            Z = F.whitened_mean_step(dM, W_old, D_old, F.mean_step_null(batch.phi, batch.Q, k))
        path = torch.zeros_like(dM) if self.step_path is None else self.step_path.to(dM)
        path, log_f = F.csa_step(path, Z, F.effective_sample_size(batch.rollout_weight))
        f = torch.exp(log_f)
        return W * f[..., None, None], (D * (f * f).unsqueeze(-1)).clamp_min(self.variance_floor), path

    def _bounded(self, batch, new: tuple[Tensor, Tensor, Tensor], old: tuple[Tensor, Tensor, Tensor]
                 ) -> tuple[Tensor, Tensor, Tensor]:
        """The step control: ``new`` within :attr:`entropy_loss` and :attr:`kl_bound` of ``old``."""
        (M, W, D), (M_old, W_old, D_old) = new, old
        p = M.shape[-1]
        W, D = F.entropy_projection(W, D, W_old, D_old, p, self.entropy_loss)
        if self.kl_bound is None:
            return M, W, D
        m = F.em_moments(batch.a, batch.phi, batch.Q)
        within = F.pepper_kl(M, W, D, M_old, W_old, D_old, m.G) <= self.kl_bound  # (*B,)
        if bool(within.all()):
            return M, W, D
        update = dict(centre=self.exploration_centre, estep_at_old_mean=self._estep_at_old_mean,
                      isotropic=self.policy.isotropic, floor=self.variance_floor)
        alpha = F.trust_region_share(m, M, M_old, W_old, D_old, epsilon=self.kl_bound, gamma=self.entropy_loss,
                                     **update)
        Mr, Wr, Dr = F.regularised_update(m, alpha, M, M_old, W_old, D_old, **update)
        Wr, Dr = F.entropy_projection(Wr, Dr, W_old, D_old, p, self.entropy_loss)
        keep = within[..., None, None]
        return torch.where(keep, M, Mr), torch.where(keep, W, Wr), torch.where(within[..., None], D, Dr)

    def forward(self, td: TensorDictBase) -> TensorDict:
        pol, batch = self.policy, self.prepare(td)
        a, phi, Q = batch.a, batch.phi, batch.Q
        ref = self._reference_for(batch)
        if ref is None:  # the batch is new: its E-step is at the current parameters
            ref = (pol.M.detach(), pol.W.detach(), pol.D.detach(), pol.M.detach())
        M_e, W_e, D_e, centre = ref
        Ez, C = F.pepper_e_step(a - phi @ M_e.transpose(-1, -2), W_e, D_e)
        marginal = F.pepper_marginal_log_likelihood(a, phi, Q, pol.M, W_e, D_e)
        r = a - phi @ centre.transpose(-1, -2)
        bound = F.pepper_expected_log_likelihood(r, phi, Q, Ez, C, pol.W, pol.D)
        out = {"loss_em": -(marginal + bound).sum()}
        out.update(self._diagnostics(batch))
        return TensorDict(out, batch_size=[])
