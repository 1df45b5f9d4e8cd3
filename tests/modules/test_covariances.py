"""PoWER's covariance kinds (``modules/covariances.py``): each kind's sampled ``Theta`` has the
covariance the kind stores, and the updates of ``DiagonalCovariance`` and ``FullCovariance``
are the closed form of PoWER's Eq. 2.17 on a batch small enough to check by hand."""

from types import SimpleNamespace

import pytest
import torch

from torch_pepper import PoWERPolicy
from torch_pepper.modules.covariances import (
    DiagonalCovariance,
    FullCovariance,
    power_covariance,
)

torch.set_num_threads(1)
F64 = torch.float64
N = 20_000


def policy(kind, d=2, p=3):
    """A PoWER policy of ``kind`` with a non-trivial covariance and mean."""
    pol = PoWERPolicy(action_dim=d, feature_dim=p, covariance=kind, init_variance=0.3, dtype=F64)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        pol.M.copy_(torch.randn(d, p, generator=g, dtype=F64))
        if kind == "diagonal":
            pol.var.copy_(torch.rand(d, p, generator=g, dtype=F64) + 0.1)
        if kind == "full":
            A = torch.randn(d, p, p, generator=g, dtype=F64)
            pol.Sigma.copy_(A @ A.transpose(-1, -2) + 0.1 * torch.eye(p, dtype=F64))
        if kind == "joint":
            A = torch.randn(d, d, generator=g, dtype=F64)
            pol.S.copy_(A @ A.T + 0.1 * torch.eye(d, dtype=F64))
    return pol


def vec_covariance(pol):
    """The covariance of ``vec(Theta)`` (row-major, index ``i * p + j``) the kind says it samples."""
    d, p = pol.action_dim, pol.feature_dim
    if pol.kind.name in ("static", "diagonal"):
        return torch.diag(pol.var.detach().reshape(d * p))  # every parameter on its own
    if pol.kind.name == "full":
        return torch.block_diag(*pol.Sigma.detach())  # rows independent, row i ~ N(0, Sigma_i)
    return torch.kron(pol.S.detach(), torch.eye(p, dtype=F64))  # columns independent, each ~ N(0, S)


@pytest.mark.parametrize("kind", ["static", "diagonal", "full", "joint"])
def test_sampled_theta_has_the_kinds_covariance(kind):
    pol = policy(kind)
    assert pol.kind.name == kind and isinstance(pol.kind, type(power_covariance(kind)))
    theta = pol.sample_theta(N, torch.Generator().manual_seed(1)).detach()  # (N, d, p)
    assert theta.shape == (N, 2, 3)
    e = (theta - pol.M.detach()).reshape(N, -1)
    mean_se = vec_covariance(pol).diagonal().sqrt() / N**0.5
    assert (e.mean(0).abs() < 5 * mean_se).all()  # drawn around M
    cov = e.T @ e / N
    want = vec_covariance(pol)
    # the standard error of an empirical covariance entry: sqrt((S_aa S_bb + S_ab^2) / N)
    se = ((want.diagonal()[:, None] * want.diagonal()[None, :] + want * want) / N).sqrt()
    assert ((cov - want).abs() < 5 * se).all(), (cov - want) / se


def hand_batch():
    """Three selected rollouts' exploration ``e = Theta_h - M_old`` (k=3, d=2, p=2) and their
    weights R = (1, 2, 3)."""
    e = torch.tensor([[[1.0, 0.0], [2.0, -1.0]],
                      [[0.0, 1.0], [-1.0, 1.0]],
                      [[2.0, 1.0], [0.0, 3.0]]], dtype=F64)
    R = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    batch = SimpleNamespace(rollout_weight=R, excited=lambda: torch.ones(2, dtype=torch.bool))
    return e, batch


def test_diagonal_update_is_eq_2_17s_diagonal():
    e, batch = hand_batch()
    pol = PoWERPolicy(action_dim=2, feature_dim=2, covariance="diagonal", init_variance=0.3, dtype=F64)
    var = DiagonalCovariance().update(pol, batch, e, pol.M.detach(), floor=0.0)
    # sum_h R_h e_hij^2 / sum_h R_h, entry by entry
    want = torch.tensor([[(1 * 1 + 2 * 0 + 3 * 4) / 6, (1 * 0 + 2 * 1 + 3 * 1) / 6],
                         [(1 * 4 + 2 * 1 + 3 * 0) / 6, (1 * 1 + 2 * 1 + 3 * 9) / 6]], dtype=F64)
    assert torch.allclose(var, want, rtol=1e-12, atol=0)


def test_full_update_is_eq_2_17():
    e, batch = hand_batch()
    pol = PoWERPolicy(action_dim=2, feature_dim=2, covariance="full", init_variance=0.3, dtype=F64)
    Sigma = FullCovariance().update(pol, batch, e, pol.M.detach(), floor=0.0)
    # Sigma_i = sum_h R_h e_hi e_hi^T / sum_h R_h, row i of each e_h
    want = torch.tensor([[[(1 + 0 + 12) / 6, (0 + 0 + 6) / 6], [(0 + 0 + 6) / 6, (0 + 2 + 3) / 6]],
                         [[(4 + 2 + 0) / 6, (-2 - 2 + 0) / 6], [(-2 - 2 + 0) / 6, (1 + 2 + 27) / 6]]], dtype=F64)
    assert torch.allclose(Sigma, want, rtol=1e-12, atol=1e-15)
    # an unexcited feature keeps its old block, uncorrelated with the excited ones
    batch.excited = lambda: torch.tensor([True, False])
    held = FullCovariance().update(pol, batch, e, pol.M.detach(), floor=0.0)
    assert torch.equal(held[:, 0, 0], want[:, 0, 0]) and (held[:, 0, 1] == 0).all() and (held[:, 1, 0] == 0).all()
    assert torch.equal(held[:, 1, 1], pol.Sigma.detach()[:, 1, 1])
