"""``PoWERLoss`` (``objectives/power.py``): stationarity, batching, large initial variances."""

import pytest
import torch

from tests.helpers import grads_at_em_result, power, rollout_batch
from torch_pepper import PoWERLoss, PoWERPolicy
from torch_pepper.envs import ArmTrackingEnv

torch.set_num_threads(1)


@pytest.mark.parametrize("cov", ["full", "joint"])
def test_power_at_a_large_initial_variance_stays_sampleable_in_float32(cov):
    """The 26-joint arm at s0 = 1e4: power-full's covariance used to turn indefinite at ~6 iterations."""
    env = ArmTrackingEnv(num_joints=26, horizon=50, num_features=19, batch_size=(2, 50))
    pol = PoWERPolicy(action_dim=26, feature_dim=19, covariance=cov, init_variance=1e4, batch_shape=(2,))
    loss = PoWERLoss(pol, elites=25)
    g = torch.Generator().manual_seed(0)
    for _ in range(12):
        loss.em_step(env.episode(pol.sample_theta(50, g)))
        C = pol.Sigma if cov == "full" else pol.S
        assert torch.isfinite(C).all() and torch.linalg.cholesky_ex(C).info.eq(0).all()


@pytest.mark.parametrize("cov", ["diagonal", "full", "joint"])
def test_power_loss_gradient_vanishes_at_em_step(cov):
    pol = power(cov, B=(3,), p=2)
    td = rollout_batch(pol, H=15)
    loss = PoWERLoss(pol, elites=8, variance_floor=0.0)
    for name, (g, value) in grads_at_em_result(pol, loss, td).items():
        assert g.abs().max() / (1.0 + value.abs().max()) < 1e-8, name


@pytest.mark.parametrize("cov", ["diagonal", "full", "joint"])
def test_power_batched_equals_loop(cov):
    pol = power(cov, B=(3,), p=2)
    td = rollout_batch(pol, H=10, T=4)
    PoWERLoss(pol, elites=6).em_step(td)
    for i in range(3):
        one = power(cov, p=2)
        PoWERLoss(one, elites=6).em_step(td[i])
        for name, p in one.named_parameters():
            assert torch.allclose(getattr(pol, name)[i], p, atol=1e-10, rtol=0), name
