"""The policies' samplers against their distributions (``modules/policies.py``)."""

import pytest
import torch

from tests.helpers import DT, pepper, power

torch.set_num_threads(1)


def test_pepper_sampler_moments_match_marginal():
    pol = pepper(d=4, p=3, n=2)
    with torch.no_grad():
        pol.M.copy_(torch.randn(4, 3, dtype=DT))
        pol.D.copy_(torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=DT))
    phi = torch.tensor([0.2, 0.5, 0.3], dtype=DT)
    a = pol(phi.expand(200_000, 3), pol.sample_theta(200_000, torch.Generator().manual_seed(1))).detach()
    dist = pol.distribution(phi)
    assert torch.allclose(a.mean(0), dist.mean.detach(), atol=0.01)
    assert torch.allclose(torch.cov(a.T), dist.covariance_matrix.detach(), atol=0.01)
    expect = (phi @ phi) * (pol.W @ pol.W.T + torch.diag(pol.D)).detach()
    assert torch.allclose(dist.covariance_matrix.detach(), expect, atol=1e-12)


@pytest.mark.parametrize("cov", ["static", "diagonal", "full", "joint"])
def test_power_sampler_moments_match_distribution(cov):
    pol = power(cov, d=3, p=2)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():  # a non-trivial covariance for each variant
        if cov == "diagonal":
            pol.var.copy_(torch.rand(3, 2, generator=g, dtype=DT) + 0.1)
        if cov == "full":
            A = torch.randn(3, 2, 2, generator=g, dtype=DT)
            pol.Sigma.copy_(A @ A.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=DT))
        if cov == "joint":
            A = torch.randn(3, 3, generator=g, dtype=DT)
            pol.S.copy_(A @ A.T + 0.1 * torch.eye(3, dtype=DT))
    phi = torch.tensor([0.7, 0.3], dtype=DT)
    theta = pol.sample_theta(200_000, g).detach()
    a = pol(phi.expand(200_000, 2), theta).detach()
    dist = pol.distribution(phi)
    cov_hat = torch.cov(a.T)
    target = dist.covariance_matrix if cov == "joint" else torch.diag(dist.variance)
    assert torch.allclose(cov_hat, target.detach(), atol=0.02 * target.abs().max().item())
    if cov == "full":  # the parameter-level covariance, row by row
        e = theta - pol.M.detach()
        assert torch.allclose(torch.einsum("hia,hib->iab", e, e) / e.shape[0], pol.Sigma.detach(), atol=0.03)
