"""The automatic latent dimension (``latent_dim="auto"``, beyond the thesis): its rule, its
settings and its state in one module that lives on the :class:`~torch_pepper.PePPERPolicy`
(so that ``policy.state_dict()`` carries the cooldown into checkpoints)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .. import functional as F

__all__ = ["LatentDimRule", "AutoLatentDim"]


@dataclass(frozen=True)
class LatentDimRule:
    """Settings of the prune/grow rule (see :class:`AutoLatentDim`).

    Args:
        prune_share: prune the weakest column when its share of ``trace(W W^T + D)`` is below this.
        grow_share: grow a column when the noise's share ``trace(D) / trace(W W^T + D)`` is above this.
        grow_fraction: the share of ``D`` a regrown column takes.
        patience: iterations a learner waits after a prune or a grow before the next move.
    """

    prune_share: float = 0.05
    grow_share: float = 0.8
    grow_fraction: float = 0.25
    patience: int = 5

    def __post_init__(self) -> None:
        if not 0 < self.prune_share < self.grow_share < 1:
            raise ValueError(f"need 0 < prune_share ({self.prune_share}) < grow_share ({self.grow_share}) < 1")
        if not 0 < self.grow_fraction < 1:
            raise ValueError(f"grow_fraction must be in (0, 1), got {self.grow_fraction}")
        if self.patience < 0:
            raise ValueError(f"patience must be >= 0 iterations, got {self.patience}")


class AutoLatentDim(nn.Module):
    """Prunes and regrows one column of ``W`` per learner after each EM update.

    An explained-variance rule with hysteresis on the exploration covariance ``W W^T + D``,
    with ``W`` first rotated to its principal axes
    (:func:`~torch_pepper.functional.principal_axes`): the weakest active column is pruned
    (never the last) when its share ``|w_j|^2 / trace(W W^T + D)`` is below
    ``rule.prune_share`` -- the latent space has a direction the rewarded samples no longer
    support; a zero column is grown from ``D`` when the noise's share
    ``trace(D) / trace(W W^T + D)`` is above ``rule.grow_share`` -- the subspace explains
    too little of what the samples spread over. Between the two nothing changes. After
    either move the learner waits ``rule.patience`` iterations (``cooldown``, a buffer, so
    that it is checkpointed with the policy), so that EM can settle (a new column has time
    to turn). Both moves keep ``trace(W W^T + D)`` unchanged
    (:func:`~torch_pepper.functional.prune_latent_column`,
    :func:`~torch_pepper.functional.grow_latent_column`).

    Args:
        batch_shape: the policy's learner dims ``*B``.
        rule: the settings.

    >>> auto = AutoLatentDim((2,))
    >>> W = torch.zeros(2, 4, 2)
    >>> W[..., 0] = 1.0  # one active column, |w|^2 = 4
    >>> D = torch.tensor([[1.0] * 4, [10.0] * 4])  # noise shares 4 / 8 and 40 / 44 of the trace
    >>> W, D = auto(W, D)
    >>> (W * W).sum(-2).gt(0).sum(-1).tolist(), auto.cooldown.tolist()  # the second grew a column
    ([1, 2], [0, 5])
    """

    cooldown: Tensor

    def __init__(self, batch_shape: Sequence[int], rule: LatentDimRule | None = None,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        self.rule = LatentDimRule() if rule is None else rule
        # iterations until a learner may prune or grow again (set after either move): (*B,)
        self.register_buffer("cooldown", torch.zeros(tuple(batch_shape), dtype=torch.long, device=device))

    @torch.no_grad()
    def forward(self, W: Tensor, D: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """One move per learner: ``W`` ``(*B, d, n)``, ``D`` ``(*B, d)`` -> the new ``(W, D)``
        (rotated to principal axes); advances :attr:`cooldown`. ``generator`` draws the
        signs of a regrown column."""
        rule = self.rule
        W, D = F.principal_axes(W, D)  # columns = principal directions
        var = F.latent_column_variances(W)  # (*B, n)
        active = var > 0
        total = var.sum(-1) + D.sum(-1)  # trace(W W^T + D): (*B,)
        weakest = torch.where(active, var, torch.full_like(var, float("inf"))).amin(-1)
        calm = self.cooldown == 0
        prune = (weakest < rule.prune_share * total) & (active.sum(-1) > 1) & calm
        grow = ~prune & calm & (D.sum(-1) > rule.grow_share * total) & (active.sum(-1) < W.shape[-1])
        W, D = F.prune_latent_column(W, D, prune)
        W, D = F.grow_latent_column(W, D, grow, rule.grow_fraction, generator)
        self.cooldown.copy_(torch.where(grow | prune, rule.patience, (self.cooldown - 1).clamp_min(0)))
        return W, D

    def extra_repr(self) -> str:
        return repr(self.rule)
