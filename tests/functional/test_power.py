"""PoWER's covariance updates (``functional/power.py``) and the covariance floor."""

import torch

from tests.helpers import DT
from torch_pepper import functional as F

torch.set_num_threads(1)


def test_floor_survives_float32_and_is_bit_exact_where_the_absolute_floor_dominates():
    g = torch.Generator().manual_seed(2)
    e = torch.randn(3, 1, 8, generator=g) * 100.0  # k = 3 rollouts, p = 8: rank 3, entries ~1e4
    R = torch.rand(3, generator=g) + 0.5
    S = torch.einsum("h,hia,hib->iab", R, e, e) / R.sum()
    eye = torch.eye(8)
    assert torch.equal(S + 1e-6 * eye, S)  # the added floor is lost to float32's rounding
    floored = F.power_full_update(e, R, floor=1e-6)
    assert torch.linalg.cholesky_ex(floored).info.item() == 0
    assert (floored.diagonal(dim1=-2, dim2=-1) > S.diagonal(dim1=-2, dim2=-1)).all()  # a floor that survives
    assert (floored - S).abs().max() < 1e-3 * S.abs().max()  # a few ulps, no more
    small = S * 1e-6  # moderate variances: exactly S + floor I, as before
    assert torch.equal(F.floor_covariance(small, 1e-6), small + 1e-6 * eye)


def test_power_covariance_is_stationary_point_of_weighted_likelihood():
    g = torch.Generator().manual_seed(5)
    k, d, p = 30, 3, 4
    e, R = torch.randn(k, d, p, generator=g, dtype=DT), torch.rand(k, generator=g, dtype=DT)
    S = F.power_covariance_update(e, R, kind="full", floor=0.0).requires_grad_()
    (R * F.gaussian_log_likelihood(e, S.unsqueeze(0)).sum(-1)).sum().backward()
    assert S.grad.abs().max() < 1e-9
    diag = F.power_covariance_update(e, R, kind="diagonal", floor=0.0)
    assert torch.allclose(diag, torch.diagonal(S.detach(), dim1=-2, dim2=-1), atol=1e-12)
