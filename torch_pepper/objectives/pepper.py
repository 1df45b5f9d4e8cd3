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
    """PePPER's EM (Alg. 1 with ``noise="isotropic"``, Alg. 2 with ``"diagonal"``).

    ``em_step(td)``: M (3.16) first, then the E-step (3.12, 3.13), then W (3.20), then D
    (3.31) or ``sigma^2`` (3.23). Feature directions no weighted, valid sample excited (late
    time features no selected episode reached) keep their old mean
    (:func:`~torch_pepper.functional.mean_update`). The E-step's mean (``estep``): ``"new-mean"`` (default)
    takes it at the point the exploration is measured from (the centre below: ``M'`` for
    the default ``c = 0``); ``"old-mean"`` at ``M_old``, the order of the thesis's
    pseudo-code.

    ``exploration_centre=c`` (beyond the thesis; 0, the thesis's, by default) measures the
    exploration for W and D (and, with ``estep="new-mean"``, the E-step) from
    ``(1 - c) M' + c M_old``: with ``c = 1`` from the mean the rollouts were drawn around, as
    PoWER and CMA-ES's rank-mu update do, so a consistent mean shift widens the exploration
    along it instead of shrinking it. With ``latent_dim="auto"`` on the policy, its
    :attr:`~torch_pepper.PePPERPolicy.latent_adapter` prunes or grows a column after each
    update (``generator`` draws a regrown column's signs).

    ``step_size="csa"`` (beyond the thesis; :mod:`torch_pepper.functional.step_size`):
    CMA-ES's cumulative step-size adaptation on top of EM. The mean steps, whitened by their
    distribution under random selection, accumulate in :attr:`step_path`; after each
    update the exploration ``W W^T + D`` is scaled up where the path is longer than under
    random selection (the steps go one way) and down where it is shorter (they cancel).
    ``None`` (the default): EM alone. ``mirrored=True`` tells it that the batch's rollouts
    come in mirrored pairs, rows ``h`` and ``h + ceil(H / 2)`` drawn as ``M +- X``
    (:class:`~torch_pepper.search.EMSearch` with ``mirrored=True`` draws them so), whose
    mean steps have their own null (:func:`~torch_pepper.functional.mirrored_pairing`).

    Step control (beyond the thesis; :mod:`torch_pepper.functional.trust_region`). With
    ``entropy_loss=gamma`` the new exploration ``W W^T + D`` loses at most ``gamma`` nats of
    entropy per parameter (it is scaled up where it would lose more). With ``kl_bound=epsilon``
    the new search distribution over ``Theta`` stays within ``KL(new || old) <= epsilon`` of
    the old one (in nats per sample: the mean over the batch's steps of the KL between the
    action distributions, or per column of ``Theta`` in parameter space; see
    :func:`~torch_pepper.functional.pepper_kl`): where the update (after the entropy bound)
    goes further, it is replaced by the EM update regularised towards the old distribution
    with the least weight that meets the bound; mean and exploration are governed together. Learners within both bounds keep
    the plain update bit for bit; ``None`` (the default) switches a bound off. ``loss_em`` is
    the plain update's objective (its gradient vanishes at a bounded result only where the
    bounds were slack).

    ``forward(td)``: ``loss_em`` = minus [the weighted marginal log-likelihood
    ``sum Q log N(a; M phi, |phi|^2 (W W^T + D))`` in M, plus the expected complete-data bound
    in W and D with the E-step statistics held fixed] (per learner, summed over learners).
    The E-step statistics are those of the parameters that drew the batch: the policy's
    current ones, or, once ``em_step`` has consumed a batch with the same content (the batch
    or a copy of it), the ones it started from -- so that the gradient of ``loss_em``
    vanishes at ``em_step``'s result.

    Input: a TensorDict ``[*B, H, T]`` with ``"features"``, ``"action"``,
    ``("next", "reward")``, ``("next", "done")``, one episode per row from its first step
    (see :meth:`~torch_pepper.objectives.base._EMLoss.prepare`).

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
        mirrored: bool = False,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> None:
        super().__init__(policy, **kwargs)
        if step_size not in (None, "csa"):
            raise ValueError(f"step_size must be None or 'csa', got {step_size!r}")
        if step_size is not None and (kl_bound is not None or entropy_loss is not None):
            raise ValueError("step_size='csa' rescales the exploration after the update, which would void kl_bound "
                             "and entropy_loss: choose one step control (step_size=None with the bounds)")
        self.step_size, self.mirrored = step_size, bool(mirrored)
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
    def em_step(self, td: TensorDictBase) -> TensorDict:
        """One closed-form EM update, written into the policy. Returns diagnostics ``[*B]``.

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
            W, D, path = self._adapted_scale(batch, M - M_old, W, D, W_old, D_old)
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

    def _adapted_scale(self, batch, dM: Tensor, W: Tensor, D: Tensor, W_old: Tensor, D_old: Tensor
                       ) -> tuple[Tensor, Tensor, Tensor]:
        """CSA: ``W, D`` scaled by the path's verdict on the mean step ``dM``, and the new path."""
        k = batch.rollout_weight.shape[-1]
        if self.mirrored:
            pairing = F.mirrored_pairing(batch.idx, batch.returns.shape[-1])
            V, scale = F.mirrored_mean_step_null(batch.phi, batch.Q, k, pairing)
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
