"""PoWER's exploration covariances (2.17; Kober & Peters 2011), one small class per kind.

Each kind says, in one place, how its covariance is stored on the policy, sampled,
turned into the action marginal, updated in closed form, scored by the loss and summarised
as an exploration variance. :class:`~torch_pepper.PoWERPolicy` picks its kind once from the
``covariance`` string (:func:`power_covariance`); nothing else tests that string.

Shapes: ``*B`` learner dims, ``*R`` rollout dims, ``k`` selected rollouts, ``d`` action
dims, ``p`` features; ``view(x)`` spreads a ``(*B, ...)`` tensor over the rollout/time dims.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.distributions import Distribution, Independent, MultivariateNormal, Normal

from .. import functional as F

__all__ = ["PoWERCovariance", "StaticCovariance", "DiagonalCovariance", "FullCovariance",
           "JointCovariance", "power_covariance"]

View = Callable[[Tensor], Tensor]


def _independent(loc: Tensor, var: Tensor) -> Distribution:
    """Independent action dims (PoWER never correlates them), variance ``var`` ``(*B, *S, d)``."""
    return Independent(Normal(loc, var.sqrt()), 1)


class PoWERCovariance:
    """One PoWER covariance kind. Subclasses name the policy attribute that holds it."""

    #: the ``covariance`` string of :class:`~torch_pepper.PoWERPolicy`
    name: str
    #: the policy attribute holding the covariance (an ``nn.Parameter`` or a buffer)
    attr: str
    #: whether the update and the loss need each rollout's ``Theta_h`` (exploration from M_old)
    needs_theta: bool = True

    def create(self, policy: nn.Module, s0: float) -> None:
        """Register the covariance on ``policy``, every variant starting at ``s0 I``."""
        raise NotImplementedError

    def value(self, policy: nn.Module) -> Tensor:
        return getattr(policy, self.attr)

    def sample(self, policy: nn.Module, G: Tensor, view: View) -> Tensor:
        """Exploration ``E`` ``(*B, *R, d, p)`` from standard normal ``G`` of the same shape."""
        raise NotImplementedError

    def distribution(self, policy: nn.Module, features: Tensor, loc: Tensor, view: View) -> Distribution:
        """The action marginal for ``features: (*B, *S, p)`` around ``loc: (*B, *S, d)``."""
        raise NotImplementedError

    def update(self, policy: nn.Module, batch, e: Tensor | None, M_new: Tensor, floor: float) -> Tensor | None:
        """The closed-form new covariance from an ``EMBatch`` (None: the kind stays fixed).

        ``e``: ``(*B, k, d, p)`` exploration ``Theta_h - M_old`` (None unless
        :attr:`needs_theta`); ``M_new``: ``(*B, d, p)``. Per-parameter kinds keep the old
        exploration of the features no weighted sample excited (``batch.excited()``).
        """
        raise NotImplementedError

    def log_likelihood(self, policy: nn.Module, batch, e: Tensor | None) -> Tensor | float:
        """The weighted log-likelihood, in the covariance, that :meth:`update` maximises: ``(*B,)``."""
        raise NotImplementedError

    def exploration_variance(self, policy: nn.Module) -> Tensor:
        """Mean variance per parameter, ``(*B,)``."""
        raise NotImplementedError


class DiagonalCovariance(PoWERCovariance):
    """``power-diagonal``: one variance per parameter, ``var``: ``(*B, d, p)``, row ``i`` of ``E``
    ~ ``N(0, diag(var_i))``; updated by :func:`~torch_pepper.functional.power_diagonal_update`."""

    name, attr = "diagonal", "var"

    def create(self, policy, s0):
        d, p, f = policy.action_dim, policy.feature_dim, policy._factory
        policy.var = nn.Parameter(torch.full((*policy.batch_shape, d, p), s0, **f))

    def sample(self, policy, G, view):
        return view(policy.var.sqrt()) * G

    def distribution(self, policy, features, loc, view):
        # a_i = Theta_i phi: variance phi^T diag(var_i) phi
        return _independent(loc, ((features * features).unsqueeze(-2) * view(policy.var)).sum(-1))

    def update(self, policy, batch, e, M_new, floor):
        var = F.power_diagonal_update(e, batch.rollout_weight, floor=floor)  # diag of (2.17)
        excited = batch.excited()  # (*B, p)
        if bool(excited.all()):
            return var
        return torch.where(excited.unsqueeze(-2), var, policy.var.detach())  # unexcited: the old variances

    def log_likelihood(self, policy, batch, e):
        var = policy.var.unsqueeze(-3)  # (*B, 1, d, p)
        terms = -0.5 * (torch.log(var) + e * e / var)  # log N(e_hij; 0, var_ij) + const: (*B, k, d, p)
        excited = batch.excited()[..., None, None, :]  # unexcited features are held: not scored
        ll = torch.where(excited, terms, torch.zeros_like(terms)).sum((-1, -2))  # (*B, k)
        return (batch.rollout_weight * ll).sum(-1)

    def exploration_variance(self, policy):
        return policy.var.mean((-1, -2))


class StaticCovariance(DiagonalCovariance):
    """``power-static``: ``Sigma_i = s0 I``, fixed (a buffer, never updated)."""

    name, needs_theta = "static", False

    def create(self, policy, s0):
        d, p, f = policy.action_dim, policy.feature_dim, policy._factory
        policy.register_buffer("var", torch.full((*policy.batch_shape, d, p), s0, **f))

    def update(self, policy, batch, e, M_new, floor):
        return None

    def log_likelihood(self, policy, batch, e):
        return 0.0


class FullCovariance(PoWERCovariance):
    """``power-full``: a full ``p x p`` ``Sigma_i`` per action dim, ``Sigma``: ``(*B, d, p, p)``;
    updated by :func:`~torch_pepper.functional.power_full_update` (2.17)."""

    name, attr = "full", "Sigma"

    def create(self, policy, s0):
        d, p, f = policy.action_dim, policy.feature_dim, policy._factory
        policy.Sigma = nn.Parameter(s0 * torch.eye(p, **f).expand(*policy.batch_shape, d, p, p).clone())

    def sample(self, policy, G, view):
        L = torch.linalg.cholesky(policy.Sigma)  # (*B, d, p, p)
        return (view(L) @ G.unsqueeze(-1)).squeeze(-1)  # row i: L_i g_i

    def distribution(self, policy, features, loc, view):
        return _independent(loc, torch.einsum("...p,...ipq,...q->...i", features, view(policy.Sigma), features))

    def update(self, policy, batch, e, M_new, floor):
        Sigma = F.power_full_update(e, batch.rollout_weight, floor=floor)  # (*B, d, p, p)
        excited = batch.excited()  # (*B, p)
        if bool(excited.all()):
            return Sigma
        # unexcited features keep their old block, uncorrelated with the excited ones: both
        # blocks are positive definite, so the whole is
        ex = excited[..., None, :]  # (*B, 1, p)
        pair = ex.unsqueeze(-1) & ex.unsqueeze(-2)  # (*B, 1, p, p)
        held = (~ex).unsqueeze(-1) & (~ex).unsqueeze(-2)
        old = torch.where(held, policy.Sigma.detach(), torch.zeros_like(Sigma))
        return torch.where(pair, Sigma, old)

    def log_likelihood(self, policy, batch, e):
        Sigma = policy.Sigma.unsqueeze(-4)  # (*B, 1, d, p, p)
        excited = batch.excited()
        if not bool(excited.all()):  # the marginal of the excited features (the held ones are not scored)
            ex = excited[..., None, None, :]  # (*B, 1, 1, p)
            pair = ex.unsqueeze(-1) & ex.unsqueeze(-2)
            eye = torch.eye(Sigma.shape[-1], dtype=Sigma.dtype, device=Sigma.device)
            Sigma = torch.where(pair, Sigma, torch.where((~ex).unsqueeze(-1) & (eye > 0), eye, 0.0))
            e = torch.where(ex, e, torch.zeros_like(e))
        ll = F.gaussian_log_likelihood(e, Sigma).sum(-1)  # (*B, k)
        return (batch.rollout_weight * ll).sum(-1)

    def exploration_variance(self, policy):
        return torch.diagonal(policy.Sigma, dim1=-2, dim2=-1).mean((-1, -2))


class JointCovariance(PoWERCovariance):
    """``power-joint``: one ``d x d`` covariance ``S`` over the action dims shared by all
    features, ``Theta = M + L G`` with ``S = L L^T``; ``S' = sum w r r^T / sum Q`` with
    ``r = a - M' phi`` (:func:`~torch_pepper.functional.power_joint_update`)."""

    name, attr, needs_theta = "joint", "S", False

    def create(self, policy, s0):
        d, f = policy.action_dim, policy._factory
        policy.S = nn.Parameter(s0 * torch.eye(d, **f).expand(*policy.batch_shape, d, d).clone())

    def sample(self, policy, G, view):
        return view(torch.linalg.cholesky(policy.S)) @ G  # L G

    def distribution(self, policy, features, loc, view):
        sq = (features * features).sum(-1)[..., None, None]  # |phi|^2
        return MultivariateNormal(loc, covariance_matrix=sq * view(policy.S))  # N(M phi, |phi|^2 S)

    def update(self, policy, batch, e, M_new, floor):
        w, _ = F.feature_weights(batch.Q, batch.phi)
        r = batch.a - batch.phi @ M_new.transpose(-1, -2)  # (*B, N, d)
        return F.power_joint_update(r, w, batch.Q, floor=floor)

    def log_likelihood(self, policy, batch, e):
        # sum Q log N(r; 0, |phi|^2 S), r from the current mean, held fixed
        Q, phi = batch.Q, batch.phi
        phi_sq = (phi * phi).sum(-1)
        r0 = (batch.a - phi @ policy.M.detach().transpose(-1, -2)).detach()
        safe = torch.where(Q > 0, phi_sq, torch.ones_like(phi_sq))
        ll = F.gaussian_log_likelihood(r0, safe[..., None, None] * policy.S.unsqueeze(-3))
        return (Q * ll).sum(-1)

    def exploration_variance(self, policy):
        return torch.diagonal(policy.S, dim1=-2, dim2=-1).mean(-1)


_KINDS = {kind.name: kind for kind in (StaticCovariance, DiagonalCovariance, FullCovariance, JointCovariance)}


def power_covariance(name: str) -> PoWERCovariance:
    """The kind for a ``covariance`` string: ``"static"``, ``"diagonal"``, ``"full"`` or ``"joint"``.

    >>> power_covariance("full").attr
    'Sigma'
    """
    if name not in _KINDS:
        raise ValueError(f"covariance must be 'static', 'diagonal', 'full' or 'joint', got {name!r}")
    return _KINDS[name]()
