"""REPS's temperature and weights (``functional/reps.py``)."""

import math

import pytest
import torch

from tests.helpers import DT
from torch_pepper import functional as F

torch.set_num_threads(1)


@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0, 2.0])
def test_reps_temperature_solves_the_dual_and_meets_the_kl_bound(epsilon):
    from scipy.optimize import minimize_scalar

    R = torch.randn(4, 50, generator=torch.Generator().manual_seed(0), dtype=DT) * torch.tensor([[0.1], [1.0], [10.0], [300.0]], dtype=DT)
    eta = F.reps_temperature(R, epsilon)
    assert torch.allclose(F.reps_kl(R, eta), torch.full((4,), epsilon, dtype=DT), atol=1e-8)
    for b in range(4):
        r = R[b]

        def dual(log_eta):  # g(eta) = eta eps + eta log mean exp(R / eta), computed stably
            e = math.exp(log_eta)
            return e * epsilon + e * (torch.logsumexp(r / e, 0).item() - math.log(len(r)))

        best = minimize_scalar(dual, bounds=(math.log(eta[b].item()) - 5, math.log(eta[b].item()) + 5),
                               method="bounded", options={"xatol": 1e-12})
        assert abs(math.exp(best.x) / eta[b].item() - 1) < 1e-4
    w = F.reps_weights(R, epsilon)
    assert torch.allclose(w.amax(-1), torch.ones(4, dtype=DT)) and (w > 0).all()


def test_masked_reps_weights_equal_reps_on_the_valid_subset():
    g = torch.Generator().manual_seed(6)
    R = torch.randn(3, 12, generator=g, dtype=DT) * 5
    mask = torch.rand(3, 12, generator=g) > 0.4
    mask[:, 0] = True
    w = F.reps_weights(R, 0.8, mask=mask)
    assert (w[~mask] == 0).all()
    for b in range(3):
        assert torch.allclose(w[b, mask[b]], F.reps_weights(R[b, mask[b]], 0.8), atol=1e-12)
    eta = F.reps_temperature(R, 0.8, mask=mask)
    assert torch.allclose(F.reps_kl(R, eta, mask), torch.full((3,), 0.8, dtype=DT), atol=1e-8)
    with pytest.raises(ValueError, match="at least one valid sample"):
        F.reps_weights(R, 0.8, mask=torch.zeros_like(mask))
