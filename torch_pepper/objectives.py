"""EM objectives in torchrl's ``LossModule`` mould: ``forward`` for the loss, ``em_step`` for
the closed-form update written into the policy in place (no optimiser)."""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from . import functional as F
from .policies import THETA_KEY, PePPERPolicy, PoWERPolicy

__all__ = ["PePPERLoss", "PoWERLoss", "EMBatch"]


@dataclass
class EMBatch:
    """The selected rollouts of a batch, flattened to samples (``N = k T``).

    ``a``: ``(*B, N, d)``; ``phi``: ``(*B, N, p)``; ``Q``: ``(*B, N)`` (0 on masked steps);
    ``R``: ``(*B, k)`` total returns of the selected rollouts; ``theta``: ``(*B, k, d, p)`` or
    None; ``returns``: ``(*B, H)`` every rollout's total return (after the reward transform).
    """

    a: Tensor
    phi: Tensor
    Q: Tensor
    R: Tensor
    theta: Tensor | None
    returns: Tensor


class _EMLoss(LossModule):
    """Shared part of the EM losses: key names, validation, weights and elite selection.

    Args:
        policy: the policy to update.
        elites: ``k``, how many of the ``H`` rollouts (best total return) the update uses;
            ``None`` = all.
        temperature: if given, ``lambda`` of the exponential transform (2.13): the rewards in
            the batch are signed (minus a cost) and become ``exp(lambda (r - max r))``, in log
            space (:func:`torch_pepper.functional.exp_reward`). ``None``: the rewards are
            already improper probabilities (``>= 0``) and are used as they are.
        variance_floor: lower bound (rad^2) of every exploration variance after an update.
        weighting: ``"topk"`` (the thesis: the ``k`` best rollouts, weighted by their
            reward-to-go ``Q_t``) or ``"reps"`` (episode-based REPS: every kept rollout
            weighted by ``exp(R_h / eta)``, ``eta`` from the dual of ``KL <= epsilon``,
            :func:`torch_pepper.functional.reps_temperature`; rewards may be signed).
        epsilon: the REPS KL bound (only with ``weighting="reps"``).
        credit: what REPS weighs (only with ``weighting="reps"``): ``"episode"`` (default):
            every step of rollout ``h`` carries the weight of its return ``R_h``;
            ``"features"`` (beyond the thesis, for tasks without dynamics, where the reward
            at a step depends on that step's action alone): each step ``t`` is its own REPS
            problem over the rollouts, with credit ``sum_s cos(phi_s, phi_t) r_s``
            (:func:`~torch_pepper.functional.feature_credit`), its weights normalised to sum
            1 at every step; a rollout's weight ``R_h`` (for diagnostics and PoWER's
            covariances) is then the sum of its steps' weights.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the losses read; change them with ``loss.set_keys(...)``."""

        features: NestedKey = "features"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        theta: NestedKey = THETA_KEY
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy,
        *,
        elites: int | None = None,
        temperature: float | None = None,
        variance_floor: float = 1e-6,
        weighting: str = "topk",
        epsilon: float = 1.0,
        credit: str = "episode",
    ) -> None:
        super().__init__()
        if weighting not in ("topk", "reps"):
            raise ValueError(f"weighting must be 'topk' or 'reps', got {weighting!r}")
        if weighting == "reps" and temperature is not None:
            raise ValueError("REPS chooses its own temperature: pass temperature=None with weighting='reps'")
        if not epsilon > 0:
            raise ValueError(f"the REPS KL bound epsilon must be > 0, got {epsilon}")
        if credit not in ("episode", "features"):
            raise ValueError(f"credit must be 'episode' or 'features', got {credit!r}")
        if credit != "episode" and weighting != "reps":
            raise ValueError("credit='features' is a REPS weighting: pass weighting='reps' with it")
        self.weighting, self.epsilon, self.credit = weighting, float(epsilon), credit
        self.policy = policy
        self.elites = elites
        self.temperature = temperature
        self.variance_floor = float(variance_floor)
        self._reference: tuple | None = None  # (weakref to the batch, E-step parameters)

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator in EM
        pass

    @property
    def _nb(self) -> int:
        return len(self.policy.batch_shape)

    def prepare(self, td: TensorDictBase) -> EMBatch:
        """Validate a rollout batch ``[*B, H, T]`` and select its ``k`` best rollouts."""
        keys, pol, nb = self.tensor_keys, self.policy, self._nb
        if td.batch_dims != nb + 2 or tuple(td.batch_size[:nb]) != tuple(pol.batch_shape):
            raise ValueError(
                f"rollout batch has batch size {tuple(td.batch_size)}; expected "
                f"[*B, H, T] with *B = the policy's batch shape {tuple(pol.batch_shape)}"
            )
        H, T = td.batch_size[nb], td.batch_size[nb + 1]
        a, phi = td.get(keys.action), td.get(keys.features)
        if a.shape[-1] != pol.action_dim or a.dim() != nb + 3:
            raise ValueError(f"action has shape {tuple(a.shape)}; expected [*B, H, T, d={pol.action_dim}]")
        if phi.shape[-1] != pol.feature_dim or phi.dim() != nb + 3:
            raise ValueError(f"features have shape {tuple(phi.shape)}; expected [*B, H, T, p={pol.feature_dim}]")
        r = td.get(keys.reward)
        if r.numel() != td.numel():
            raise ValueError(f"reward must hold one value per step [*B, H, T, 1]; got {tuple(r.shape)}")
        r = r.reshape(td.batch_size).to(a.dtype)
        done = td.get(keys.done, None)
        mask = torch.ones_like(r, dtype=torch.bool) if done is None else F.valid_mask(done.reshape(r.shape))
        if keys.mask in td.keys(True):
            mask = mask & td.get(keys.mask).reshape(r.shape)
        if self.weighting == "reps":
            if not torch.isfinite(torch.where(mask, r, torch.zeros_like(r))).all():
                raise ValueError("reward contains NaN or infinite values: the rollout data is broken")
            returns = torch.where(mask, r, torch.zeros_like(r)).sum(-1)  # signed returns: (*B, H)
        else:
            if self.temperature is not None:
                # masked steps take the smallest valid reward: they cannot set the max (and drop out)
                fill = torch.where(mask, r, torch.full_like(r, float("inf"))).amin()
                r = F.exp_reward(torch.where(mask, r, fill), self.temperature)
            F.check_rewards(torch.where(mask, r, torch.zeros_like(r)))
            Q = F.reward_to_go(r, mask)  # (*B, H, T)
            returns = Q[..., 0]  # (*B, H)
        k = H if self.elites is None else self.elites
        if k > H:
            raise ValueError(f"elites k={k} is more than the {H} rollouts in the batch; lower --elites")
        idx = F.select_elites(returns, k)  # (*B, k)
        pick = lambda x: F.gather_rollouts(x, idx, nb)  # noqa: E731
        flat = lambda x: x.reshape(*x.shape[:nb], k * T, *x.shape[nb + 2 :])  # noqa: E731
        if self.weighting == "reps" and self.credit == "features":  # one REPS problem per step
            valid = pick(mask).transpose(-1, -2)  # (*B, T, k)
            some = valid.any(-1, keepdim=True)  # steps no kept rollout reached get no weight
            C = pick(F.feature_credit(r, phi, mask)).transpose(-1, -2)
            full = bool(valid.all())  # the unmasked REPS is cheaper
            Q = F.reps_weights(C, self.epsilon, mask=None if full else valid | ~some) * some
            Q = (Q / Q.sum(-1, keepdim=True).clamp_min(torch.finfo(Q.dtype).tiny)).transpose(-1, -2)
            R = Q.sum(-1)  # (*B, k)
        elif self.weighting == "reps":  # every step of rollout h carries the episode's REPS weight
            R = F.reps_weights(pick(returns), self.epsilon)  # (*B, k)
            Q = R.unsqueeze(-1) * pick(mask).to(R.dtype)  # (*B, k, T)
        else:
            R, Q = pick(returns), pick(Q)
        theta = td.get(keys.theta, None)
        theta = None if theta is None else pick(theta[..., 0, :, :].to(a.dtype))
        return EMBatch(a=flat(pick(a)), phi=flat(pick(phi)), Q=flat(Q), R=R, theta=theta, returns=returns)

    def _diagnostics(self, batch: EMBatch) -> dict[str, Tensor]:
        return {
            "ess": F.effective_sample_size(batch.R).detach(),
            "return_mean": batch.returns.mean(-1).detach(),
            "exploration_variance": self.exploration_variance().detach(),
        }

    def _remember(self, td: TensorDictBase, params: tuple[Tensor, ...]) -> None:
        self._reference = (weakref.ref(td), tuple(x.detach().clone() for x in params))

    def _reference_for(self, td: TensorDictBase) -> tuple[Tensor, ...] | None:
        """The parameters that drew ``td`` if ``em_step`` already consumed it, else None."""
        if self._reference is not None and self._reference[0]() is td:
            return self._reference[1]
        return None

    def exploration_variance(self) -> Tensor:
        """Mean variance per parameter of the current exploration, ``(*B,)``."""
        raise NotImplementedError


class PePPERLoss(_EMLoss):
    """PePPER's EM (Alg. 1 with ``noise="isotropic"``, Alg. 2 with ``"diagonal"``).

    ``em_step(td)``: M (3.16) first, then the E-step (3.12, 3.13) with the NEW mean (default,
    ``estep="new-mean"``) or with the old one as the thesis's pseudo-code has it
    (``estep="old-mean"``), then W (3.20), then D (3.31) or ``sigma^2`` (3.23).

    ``exploration_centre=c`` (beyond the thesis; 0, the thesis's, by default) measures the
    exploration for the E-step, W and D from ``(1 - c) M' + c M_old``: with ``c = 1`` from the
    mean the rollouts were drawn around, as PoWER and CMA-ES's rank-mu update do, so a
    consistent mean shift widens the exploration along it instead of shrinking it.
    With ``latent_dim="auto"`` on the policy, :meth:`adapt_latent_dim` runs after each update.

    ``forward(td)``: ``loss_em`` = minus [the weighted marginal log-likelihood
    ``sum Q log N(a; M phi, |phi|^2 (W W^T + D))`` in M, plus the expected complete-data bound
    in W and D with the E-step statistics held fixed] (per learner, summed over learners).
    The E-step statistics are those of the parameters that drew the batch: the policy's
    current ones, or, once ``em_step`` has consumed this very batch, the ones it started from
    -- so that the gradient of ``loss_em`` vanishes at ``em_step``'s result.

    Input: a TensorDict ``[*B, H, T]`` with ``"features"``, ``"action"``,
    ``("next", "reward")``, ``("next", "done")``.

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
        prune_share: float = 0.05,
        grow_share: float = 0.8,
        grow_fraction: float = 0.25,
        patience: int = 5,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> None:
        super().__init__(policy, **kwargs)
        if estep not in ("new-mean", "old-mean"):
            raise ValueError(f"estep must be 'new-mean' or 'old-mean', got {estep!r}")
        if not 0.0 <= exploration_centre <= 1.0:
            raise ValueError(f"exploration_centre (the old mean's share) must be in [0, 1], got {exploration_centre}")
        self.estep, self.exploration_centre = estep, float(exploration_centre)
        if not 0 < prune_share < grow_share < 1:
            raise ValueError(f"need 0 < prune_share ({prune_share}) < grow_share ({grow_share}) < 1")
        self.prune_share, self.grow_share = prune_share, grow_share
        self.grow_fraction, self.patience = grow_fraction, patience
        self.generator = generator

    @torch.no_grad()
    def adapt_latent_dim(self) -> None:
        """``latent_dim="auto"``: prune or grow one column of ``W`` per learner (in place).

        An explained-variance rule with hysteresis on the exploration covariance
        ``W W^T + D``, with ``W`` first rotated to its principal axes
        (:func:`~torch_pepper.functional.principal_axes`): the weakest active column is pruned (never the last) when its share
        ``|w_j|^2 / trace(W W^T + D)`` is below ``prune_share`` -- the latent space has a
        direction the rewarded samples no longer support; a zero column is grown from ``D``
        when the noise's share ``trace(D) / trace(W W^T + D)`` is above ``grow_share`` -- the
        subspace explains too little of what the samples spread over. Between the two nothing
        changes. After either move the learner waits ``patience`` iterations, so that EM can
        settle (a new column has time to turn). Both moves keep ``trace(W W^T + D)`` unchanged
        (:func:`~torch_pepper.functional.prune_latent_column`,
        :func:`~torch_pepper.functional.grow_latent_column`).
        """
        pol = self.policy
        W, D = F.principal_axes(pol.W.detach(), pol.D.detach())  # columns = principal directions
        var = F.latent_column_variances(W)  # (*B, n)
        active = var > 0
        total = var.sum(-1) + D.sum(-1)  # trace(W W^T + D): (*B,)
        weakest = torch.where(active, var, torch.full_like(var, float("inf"))).amin(-1)
        calm = pol.cooldown == 0
        prune = (weakest < self.prune_share * total) & (active.sum(-1) > 1) & calm
        grow = ~prune & calm & (D.sum(-1) > self.grow_share * total) & (active.sum(-1) < W.shape[-1])
        W, D = F.prune_latent_column(W, D, prune)
        W, D = F.grow_latent_column(W, D, grow, self.grow_fraction, self.generator)
        pol.W.copy_(W)
        pol.D.copy_(D)
        pol.cooldown.copy_(torch.where(grow | prune, self.patience, (pol.cooldown - 1).clamp_min(0)))

    def exploration_variance(self) -> Tensor:
        pol = self.policy
        return ((pol.W * pol.W).sum(-1) + pol.noise_diag).mean(-1)

    @torch.no_grad()
    def em_step(self, td: TensorDictBase) -> TensorDict:
        """One closed-form EM update, written into the policy. Returns diagnostics ``[*B]``."""
        pol, batch = self.policy, self.prepare(td)
        a, phi, Q = batch.a, batch.phi, batch.Q
        M_old, W_old, D_old = pol.M.detach(), pol.W.detach(), pol.D.detach()
        M = F.mean_update(a, phi, Q)  # (3.16)
        c = self.exploration_centre
        centre = M if c == 0 else (1 - c) * M + c * M_old  # where W and D measure exploration from
        M_e = (M if self.estep == "new-mean" else M_old) if c == 0 else centre  # the E-step's mean
        Ez, C = F.pepper_e_step(a - phi @ M_e.transpose(-1, -2), W_old, D_old)  # (3.12, 3.13)
        r = a - phi @ centre.transpose(-1, -2)
        w, phi_sq = F.feature_weights(Q, phi)
        S_rr, S_rz, S_zz = F.latent_moments(r, Ez, C, w, phi_sq)
        W = F.pepper_w_update(S_rz, S_zz)  # (3.20)
        D = F.pepper_noise_update(
            S_rr, S_rz, S_zz, Q, W, isotropic=pol.noise == "isotropic", floor=self.variance_floor
        )  # (3.31) / (3.23)
        self._remember(td, (M_e, W_old, D_old, centre))
        pol.M.copy_(M)
        pol.W.copy_(W)
        pol.D.copy_(D)
        diagnostics = self._diagnostics(batch)
        if pol.auto_latent:
            self.adapt_latent_dim()
        return TensorDict(diagnostics, batch_size=pol.batch_shape)

    def forward(self, td: TensorDictBase) -> TensorDict:
        pol, batch = self.policy, self.prepare(td)
        a, phi, Q = batch.a, batch.phi, batch.Q
        ref = self._reference_for(td)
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


class PoWERLoss(_EMLoss):
    """PoWER's EM (2.17; Kober & Peters 2011) for every :class:`PoWERPolicy` covariance.

    Mean: the basis-weighted update (3.16), as PePPER's. Exploration: ``static`` none;
    ``diagonal``/``full``: ``Sigma_i' = sum_h R_h e_hi e_hi^T / sum_h R_h`` with
    ``e_h = Theta_h - M_old`` (needs ``("exploration", "theta")``), diagonal or full;
    ``joint``: ``S' = sum w r r^T / sum Q`` with ``r = a - M' phi``.

    ``forward(td)``: ``loss_em`` = minus [``sum Q log N(a; M phi, |phi|^2 I)`` in M (the
    objective of the basis-weighted mean) plus the return-weighted log-likelihood of the
    exploration in the covariance], stationary at ``em_step``'s result on the same batch.
    """

    policy: PoWERPolicy

    def exploration_variance(self) -> Tensor:
        pol = self.policy
        if pol.covariance == "full":
            return torch.diagonal(pol.Sigma, dim1=-2, dim2=-1).mean((-1, -2))
        if pol.covariance == "joint":
            return torch.diagonal(pol.S, dim1=-2, dim2=-1).mean(-1)
        return pol.var.mean((-1, -2))

    def _exploration(self, batch: EMBatch, M_ref: Tensor) -> Tensor:
        if batch.theta is None:
            raise ValueError(
                f"PoWER's {self.policy.covariance} covariance update needs each rollout's "
                f"exploration under {self.tensor_keys.theta}"
            )
        return batch.theta - M_ref.unsqueeze(-3)  # (*B, k, d, p)

    @torch.no_grad()
    def em_step(self, td: TensorDictBase) -> TensorDict:
        """One closed-form EM update, written into the policy. Returns diagnostics ``[*B]``."""
        pol, batch = self.policy, self.prepare(td)
        M_old = pol.M.detach().clone()
        M = F.mean_update(batch.a, batch.phi, batch.Q)
        if pol.covariance in ("diagonal", "full"):
            new = F.power_covariance_update(
                self._exploration(batch, M_old), batch.R, kind=pol.covariance, floor=self.variance_floor
            )
            (pol.var if pol.covariance == "diagonal" else pol.Sigma).copy_(new)
        elif pol.covariance == "joint":
            w, _ = F.feature_weights(batch.Q, batch.phi)
            r = batch.a - batch.phi @ M.transpose(-1, -2)
            pol.S.copy_(F.power_joint_update(r, w, batch.Q, floor=self.variance_floor))
        self._remember(td, (M_old,))
        pol.M.copy_(M)
        return TensorDict(self._diagnostics(batch), batch_size=pol.batch_shape)

    def forward(self, td: TensorDictBase) -> TensorDict:
        pol, batch = self.policy, self.prepare(td)
        a, phi, Q = batch.a, batch.phi, batch.Q
        w, phi_sq = F.feature_weights(Q, phi)
        r = a - phi @ pol.M.transpose(-1, -2)
        objective = -0.5 * (w * (r * r).sum(-1)).sum(-1)  # sum Q log N(a; M phi, |phi|^2 I) + const
        if pol.covariance in ("diagonal", "full"):
            ref = self._reference_for(td)
            e = self._exploration(batch, ref[0] if ref is not None else pol.M.detach())
            if pol.covariance == "diagonal":
                ll = -0.5 * (torch.log(pol.var).unsqueeze(-3) + e * e / pol.var.unsqueeze(-3)).sum((-1, -2))
            else:
                ll = F.gaussian_log_likelihood(e, pol.Sigma.unsqueeze(-4)).sum(-1)  # (*B, k)
            objective = objective + (batch.R * ll).sum(-1)
        elif pol.covariance == "joint":
            r0 = r.detach()
            safe = torch.where(Q > 0, phi_sq, torch.ones_like(phi_sq))
            ll = F.gaussian_log_likelihood(r0, safe[..., None, None] * pol.S.unsqueeze(-3))
            objective = objective + (Q * ll).sum(-1)
        out = {"loss_em": -objective.sum()}
        out.update(self._diagnostics(batch))
        return TensorDict(out, batch_size=[])
