"""Policies with per-episode parameter-space exploration (thesis Sec. 3.2-3.5, Eq. 2.17).

A policy holds the mean ``M`` (``(*B, d, p)``) and its exploration, with any leading
learner dims ``*B`` (independent learners, e.g. 30 trials updated as one tensor program).
For each rollout the exploration is drawn once and held: ``Theta_h`` (``(*B, H, d, p)``),
action ``a_t = Theta_h phi_t`` (3.4).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.distributions import Distribution, LowRankMultivariateNormal

from .covariances import power_covariance
from ..functional import latent_column_variances
from .latent_dim import AutoLatentDim, LatentDimRule

__all__ = ["PePPERPolicy", "PoWERPolicy", "THETA_KEY", "DEFAULT_INIT_VARIANCE", "apply_theta"]

#: The thesis's arm exploration, ``I * 15`` read as 15 deg^2 per parameter, in rad^2.
DEFAULT_INIT_VARIANCE = 15.0 * (math.pi / 180.0) ** 2
#: Where a rollout's held exploration ``Theta_h`` (``(d, p)``) lives in a TensorDict.
THETA_KEY = ("exploration", "theta")


def apply_theta(theta: Tensor, features: Tensor, batch_shape: torch.Size) -> Tensor:
    """``theta @ phi`` with ``theta: (*B, *R, d, p)`` and ``features: (*B, *S, p)``.

    ``theta``'s dims between ``*B`` and ``(d, p)`` are aligned with the leading dims of
    ``*S`` (rollouts), the rest of ``*S`` (time) broadcast.
    """
    nb = len(batch_shape)
    extra = features.dim() - 1 - (theta.dim() - 2)
    if extra < 0 or tuple(features.shape[:nb]) != tuple(batch_shape):
        raise ValueError(
            f"features of shape {tuple(features.shape)} do not start with the policy's batch "
            f"shape {tuple(batch_shape)} (and need one feature dim p={theta.shape[-1]} last)"
        )
    theta = theta.reshape(theta.shape[:-2] + (1,) * extra + theta.shape[-2:])
    return (theta @ features.unsqueeze(-1)).squeeze(-1)


class EpisodicPolicy(nn.Module):
    """Shared part: the mean ``M``, shapes, features -> mean action, checks."""

    M: nn.Parameter

    def __init__(
        self,
        *,
        action_dim: int,
        feature_dim: int,
        batch_shape: Sequence[int],
        init_variance: float,
        dtype: torch.dtype | None,
        device: torch.device | str | None,
    ) -> None:
        super().__init__()
        if action_dim < 1 or feature_dim < 1:
            raise ValueError(f"action_dim and feature_dim must be >= 1, got {action_dim}, {feature_dim}")
        if not (init_variance > 0 and math.isfinite(init_variance)):
            raise ValueError(f"init_variance must be a positive number (rad^2), got {init_variance}")
        self.action_dim, self.feature_dim = int(action_dim), int(feature_dim)
        self.batch_shape = torch.Size(batch_shape)
        self.init_variance = float(init_variance)
        self._factory = {"dtype": dtype or torch.get_default_dtype(), "device": device}
        # M = 0: the start configuration (zero offsets)
        self.M = nn.Parameter(torch.zeros(*self.batch_shape, action_dim, feature_dim, **self._factory))

    def _noise(self, shape: Sequence[int], generator: torch.Generator | None) -> Tensor:
        return torch.randn(
            tuple(shape), generator=generator, dtype=self.M.dtype, device=self.M.device
        )

    def _spread(self, x: Tensor, extra: int) -> Tensor:
        """``x`` of shape ``(*B, ...)`` with ``extra`` singleton dims after the learner dims,
        to broadcast against rollout/time dims: ``(*B, 1, ..., 1, ...)``."""
        nb = len(self.batch_shape)
        return x.reshape(x.shape[:nb] + (1,) * extra + x.shape[nb:])

    def _rollout_shape(self, num_rollouts: int | Sequence[int]) -> tuple[int, ...]:
        return (num_rollouts,) if isinstance(num_rollouts, int) else tuple(num_rollouts)

    def forward(self, features: Tensor, theta: Tensor | None = None) -> Tensor:
        """Action ``Theta phi`` (``theta`` given) or the mean action ``M phi``.

        Args:
            features: ``(*B, *S, p)``.
            theta: optional ``(*B, *R, d, p)`` held exploration, ``*R`` a prefix of ``*S``.

        Returns:
            ``(*B, *S, d)``.
        """
        return apply_theta(self.M if theta is None else theta, features, self.batch_shape)

    def sample_theta(
        self, num_rollouts: int | Sequence[int], generator: torch.Generator | None = None
    ) -> Tensor:
        """Draw each rollout's exploration once: ``(*B, *R, d, p)`` with ``R = num_rollouts``."""
        raise NotImplementedError


class PePPERPolicy(EpisodicPolicy):
    """PePPER's latent-space policy, ``Theta = M + W Z^T + E`` (3.4, 3.24).

    ``Z ~ N(0, I)`` (``p x n``), row ``i`` of ``E`` ~ ``N(0, D_ii I)``. The marginal of an
    action is ``N(M phi, |phi|^2 (W W^T + D))`` (3.8, 3.26): :meth:`distribution`.

    Args:
        action_dim: ``d``. feature_dim: ``p``. latent_dim: ``n <= d``, or ``"auto"``: ``W``
            gets ``max_latent_dim`` columns (default ``d``), all active at the start, and the
            policy's :class:`~torch_pepper.modules.latent_dim.AutoLatentDim` (:attr:`latent_adapter`,
            settings ``latent_rule``) prunes and regrows them after every EM update (a pruned
            column is zero; :attr:`active_latent_dims` counts the others, per learner).
        noise: ``"diagonal"`` (Alg. 2: ``D`` is ``(*B, d)``) or ``"isotropic"`` (Alg. 1: one
            ``sigma^2``, stored as ``D`` of shape ``(*B, 1)``).
        init_variance: total initial exploration ``s0`` per parameter (rad^2), split half into
            ``D0 = s0 / 2`` and half into ``W0`` with entries ``~ N(0, s0 / (2 n))``, so that
            ``E[diag(W W^T)] = s0 / 2``. Default: 15 deg^2.
        batch_shape: leading learner dims ``*B``.
        generator: draws ``W0`` (``W`` must never start at zero: a zero column is an EM fixed
            point).
        latent_rule: the prune/grow settings of ``latent_dim="auto"``
            (:class:`~torch_pepper.modules.latent_dim.LatentDimRule`; defaults if None).

    >>> pol = PePPERPolicy(action_dim=4, feature_dim=3, latent_dim=2, batch_shape=(5,))
    >>> pol.sample_theta(7).shape
    torch.Size([5, 7, 4, 3])
    >>> pol.distribution(torch.ones(5, 3) / 3).covariance_matrix.shape
    torch.Size([5, 4, 4])
    """

    W: nn.Parameter
    D: nn.Parameter

    def __init__(
        self,
        *,
        action_dim: int,
        feature_dim: int,
        latent_dim: int | str,
        noise: str = "diagonal",
        init_variance: float = DEFAULT_INIT_VARIANCE,
        batch_shape: Sequence[int] = (),
        generator: torch.Generator | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        max_latent_dim: int | None = None,
        latent_rule: LatentDimRule | None = None,
    ) -> None:
        super().__init__(action_dim=action_dim, feature_dim=feature_dim, batch_shape=batch_shape,
                         init_variance=init_variance, dtype=dtype, device=device)
        if noise not in ("diagonal", "isotropic"):
            raise ValueError(f"noise must be 'diagonal' or 'isotropic', got {noise!r}")
        self.noise, self.isotropic = noise, noise == "isotropic"
        auto = latent_dim == "auto"
        if auto:
            if self.isotropic:
                raise ValueError("latent_dim='auto' needs noise='diagonal' (a pruned column's variance moves into D)")
            latent_dim = action_dim if max_latent_dim is None else max_latent_dim
        elif isinstance(latent_dim, str):
            raise ValueError(f"latent_dim must be an int or 'auto', got {latent_dim!r}")
        if not 1 <= latent_dim <= action_dim:
            raise ValueError(
                f"latent_dim n={latent_dim} must be between 1 and action_dim d={action_dim}: "
                "the latent space is a subspace of the action space"
            )
        self.latent_dim = int(latent_dim)
        s0 = self.init_variance
        W0 = self._noise((*self.batch_shape, action_dim, latent_dim), generator) * math.sqrt(
            s0 / (2 * latent_dim)
        )
        self.W = nn.Parameter(W0)
        nd = 1 if self.isotropic else action_dim
        self.D = nn.Parameter(torch.full((*self.batch_shape, nd), s0 / 2, **self._factory))
        #: ``latent_dim="auto"``: the prune/grow rule with its cooldown state; else None
        self.latent_adapter = AutoLatentDim(self.batch_shape, latent_rule, device=device) if auto else None

    @property
    def active_latent_dims(self) -> Tensor:
        """Number of non-zero columns of ``W`` per learner, ``(*B,)``."""
        return (latent_column_variances(self.W.detach()) > 0).sum(-1)

    @property
    def noise_diag(self) -> Tensor:
        """``D`` as a ``(*B, d)`` diagonal (the isotropic ``sigma^2`` repeated)."""
        return self.D.expand(*self.batch_shape, self.action_dim)

    @property
    def action_covariance(self) -> Tensor:
        """``W W^T + D`` (``(*B, d, d)``): the covariance of ``Theta phi`` per unit ``|phi|^2``."""
        return self.W @ self.W.transpose(-1, -2) + torch.diag_embed(self.noise_diag)

    def sample_theta(self, num_rollouts, generator=None):
        R = self._rollout_shape(num_rollouts)
        d, p, n = self.action_dim, self.feature_dim, self.latent_dim
        lead = (*self.batch_shape, *R)
        Z = self._noise((*lead, p, n), generator)  # (*B, *R, p, n)
        E = self._noise((*lead, d, p), generator)  # (*B, *R, d, p)
        view = lambda x: self._spread(x, len(R))  # noqa: E731
        # Theta = M + W Z^T + E, E's row i ~ N(0, D_ii)
        return view(self.M) + view(self.W) @ Z.transpose(-1, -2) + view(self.noise_diag.sqrt()).unsqueeze(-1) * E

    def distribution(self, features: Tensor) -> Distribution:
        """``N(M phi, |phi|^2 (W W^T + D))`` (3.26) for ``features: (*B, *S, p)``."""
        loc = self.forward(features)  # (*B, *S, d)
        norm = features.norm(dim=-1)  # |phi|: (*B, *S)
        extra = features.dim() - 1 - len(self.batch_shape)
        W, D = self._spread(self.W, extra), self._spread(self.noise_diag, extra)
        return LowRankMultivariateNormal(
            loc, cov_factor=norm[..., None, None] * W, cov_diag=norm.unsqueeze(-1) ** 2 * D
        )


class PoWERPolicy(EpisodicPolicy):
    """PoWER's policy (2.17; Kober & Peters 2011): ``Theta = M + E``, ``E_i ~ N(0, Sigma_i)``.

    Args:
        covariance: ``"static"`` (``Sigma_i = s0 I``, fixed), ``"diagonal"`` (one variance per
            parameter, ``var``: ``(*B, d, p)``), ``"full"`` (``Sigma``: ``(*B, d, p, p)``, one
            ``p x p`` per action dim) or ``"joint"`` (one ``d x d`` covariance ``S`` over the
            action dims shared by all features: ``Theta = M + L G``, ``S = L L^T``). Chosen
            once: :attr:`kind` is the :class:`~torch_pepper.modules.covariances.PoWERCovariance`
            that samples, updates and scores it.
        init_variance: ``s0`` per parameter (rad^2); every variant starts at ``s0 I``.

    >>> pol = PoWERPolicy(action_dim=4, feature_dim=3, covariance="full")
    >>> pol.sample_theta(6).shape
    torch.Size([6, 4, 3])
    """

    def __init__(
        self,
        *,
        action_dim: int,
        feature_dim: int,
        covariance: str = "diagonal",
        init_variance: float = DEFAULT_INIT_VARIANCE,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(action_dim=action_dim, feature_dim=feature_dim, batch_shape=batch_shape,
                         init_variance=init_variance, dtype=dtype, device=device)
        self.kind = power_covariance(covariance)
        self.kind.create(self, self.init_variance)
        self.covariance = covariance

    def sample_theta(self, num_rollouts, generator=None):
        R = self._rollout_shape(num_rollouts)
        view = lambda x: self._spread(x, len(R))  # noqa: E731
        G = self._noise((*self.batch_shape, *R, self.action_dim, self.feature_dim), generator)
        return view(self.M) + self.kind.sample(self, G, view)

    def distribution(self, features: Tensor) -> Distribution:
        """The action marginal for ``features: (*B, *S, p)``.

        ``joint``: ``N(M phi, |phi|^2 S)``; otherwise independent action dims with variance
        ``phi^T Sigma_i phi`` (PoWER never correlates action dimensions).
        """
        extra = features.dim() - 1 - len(self.batch_shape)
        return self.kind.distribution(self, features, self.forward(features), lambda x: self._spread(x, extra))
