"""PoWER's EM loss (2.17; Kober & Peters 2011) for every :class:`~torch_pepper.PoWERPolicy` kind."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from .. import functional as F
from ..modules.policies import PoWERPolicy
from .base import _EMLoss

__all__ = ["PoWERLoss"]


class PoWERLoss(_EMLoss):
    """PoWER's EM (2.17; Kober & Peters 2011) for every :class:`PoWERPolicy` covariance.

    Mean: the basis-weighted update (3.16), as PePPER's. Exploration: the policy's
    :attr:`~torch_pepper.PoWERPolicy.kind` (:mod:`torch_pepper.modules.covariances`): ``static``
    none; ``diagonal``/``full``: ``Sigma_i' = sum_h R_h e_hi e_hi^T / sum_h R_h`` with
    ``e_h = Theta_h - M_old`` (needs ``("exploration", "theta")``), diagonal or full;
    ``joint``: ``S' = sum w r r^T / sum Q`` with ``r = a - M' phi``.

    A feature no weighted, valid sample excited in this batch (a late time feature that no
    selected episode reached; :func:`~torch_pepper.functional.mean_update`) keeps its column
    of ``M``, and under ``diagonal``/``full`` its old variances (``full``: its old block,
    uncorrelated with the excited features).

    ``forward(td)``: ``loss_em`` = minus [``sum Q log N(a; M phi, |phi|^2 I)`` in M (the
    objective of the basis-weighted mean) plus the return-weighted log-likelihood of the
    exploration in the covariance], stationary at ``em_step``'s result on the same batch.
    """

    policy: PoWERPolicy

    def exploration_variance(self) -> Tensor:
        return self.policy.kind.exploration_variance(self.policy)

    @torch.no_grad()
    def em_step(self, td: TensorDictBase) -> TensorDict:
        """One closed-form EM update, written into the policy. Returns diagnostics ``[*B]``.

        Nothing is written when it raises: every value is computed and checked first.
        """
        pol, batch = self.policy, self.prepare(td)
        kind = pol.kind
        M_old = pol.M.detach().clone()
        M = F.mean_update(batch.a, batch.phi, batch.Q, M_old)  # (3.16); unexcited directions keep M_old
        e = self._exploration(batch, M_old) if kind.needs_theta else None  # from the OLD mean
        cov = kind.update(pol, batch, e, M, self.variance_floor)  # (2.17), or None: fixed
        self._check_update(M=M, **{kind.attr: cov})
        self._remember(batch, (M_old,))
        if cov is not None:
            kind.value(pol).copy_(cov)
        pol.M.copy_(M)
        return TensorDict(self._diagnostics(batch), batch_size=pol.batch_shape)

    def forward(self, td: TensorDictBase) -> TensorDict:
        pol, batch = self.policy, self.prepare(td)
        a, phi, Q = batch.a, batch.phi, batch.Q
        w, _ = F.feature_weights(Q, phi)
        r = a - phi @ pol.M.transpose(-1, -2)
        objective = -0.5 * (w * (r * r).sum(-1)).sum(-1)  # sum Q log N(a; M phi, |phi|^2 I) + const
        e = None
        if pol.kind.needs_theta:  # exploration from the mean that drew the batch
            ref = self._reference_for(batch)
            e = self._exploration(batch, ref[0] if ref is not None else pol.M.detach())
        objective = objective + pol.kind.log_likelihood(pol, batch, e)
        out = {"loss_em": -objective.sum()}
        out.update(self._diagnostics(batch))
        return TensorDict(out, batch_size=[])
