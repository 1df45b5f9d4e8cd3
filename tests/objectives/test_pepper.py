"""``PePPERLoss`` (``objectives/pepper.py``): stationarity of its loss at the EM step, the
E-step order, batching, a planted factor model."""

import pytest
import torch
from tensordict import TensorDict

from tests.helpers import DT, grads_at_em_result, pepper, rollout_batch
from torch_pepper import PePPERLoss, PePPERPolicy
from torch_pepper import functional as F

torch.set_num_threads(1)


@pytest.mark.parametrize("noise", ["diagonal", "isotropic"])
@pytest.mark.parametrize(
    "estep,centre", [("new-mean", 0.0), ("old-mean", 0.0), ("new-mean", 0.5), ("old-mean", 0.5), ("new-mean", 1.0)]
)
def test_pepper_loss_gradient_vanishes_at_em_step(noise, estep, centre):
    pol = pepper(noise, B=(2,))
    td = rollout_batch(pol)
    loss = PePPERLoss(pol, elites=7, estep=estep, exploration_centre=centre, variance_floor=0.0)
    # before the update the gradient is far from zero: the check below can fail
    pol.zero_grad()
    loss(td)["loss_em"].backward()
    assert pol.M.grad.abs().max() > 1e-2
    for name, (g, value) in grads_at_em_result(pol, loss, td).items():
        scale = 1.0 + value.abs().max()
        assert g.abs().max() / scale < 1e-8, name


@pytest.mark.parametrize("centre", [0.0, 0.5])
def test_estep_order_is_honoured_at_every_exploration_centre(centre):
    """"new-mean": the E-step at the centre (1 - c) M' + c M_old; "old-mean": at M_old."""
    results = {}
    for estep in ("new-mean", "old-mean"):
        pol = pepper(B=(2,))
        td = rollout_batch(pol)
        M_old, W_old, D_old = pol.M.detach().clone(), pol.W.detach().clone(), pol.D.detach().clone()
        loss = PePPERLoss(pol, elites=7, estep=estep, exploration_centre=centre)
        batch = loss.prepare(td)
        loss.em_step(td)
        M = F.mean_update(batch.a, batch.phi, batch.Q)
        mid = (1 - centre) * M + centre * M_old
        M_e = mid if estep == "new-mean" else M_old
        Ez, C = F.pepper_e_step(batch.a - batch.phi @ M_e.transpose(-1, -2), W_old, D_old)
        w, phi_sq = F.feature_weights(batch.Q, batch.phi)
        _, S_rz, S_zz = F.latent_moments(batch.a - batch.phi @ mid.transpose(-1, -2), Ez, C, w, phi_sq)
        assert torch.allclose(pol.W, F.pepper_w_update(S_rz, S_zz), atol=1e-12)
        results[estep] = pol.W.detach().clone()
    assert (results["new-mean"] - results["old-mean"]).abs().max() > 1e-3


@pytest.mark.parametrize("noise", ["diagonal", "isotropic"])
def test_em_recovers_planted_factor_model(noise):
    g = torch.Generator().manual_seed(11)
    d, n, N = 6, 2, 40_000
    W_true = torch.randn(d, n, generator=g, dtype=DT)
    D_true = torch.full((d,), 0.2, dtype=DT) if noise == "isotropic" else torch.linspace(0.1, 0.5, d, dtype=DT)
    a = torch.randn(N, n, generator=g, dtype=DT) @ W_true.T + torch.randn(N, d, generator=g, dtype=DT) * D_true.sqrt()
    a = a + 1.5  # a mean to find
    td = TensorDict(
        {"features": torch.ones(1, N, 1, 1, dtype=DT), "action": a.reshape(1, N, 1, d),
         ("next", "reward"): torch.ones(1, N, 1, 1, dtype=DT)},
        batch_size=[1, N, 1],
    )
    pol = PePPERPolicy(action_dim=d, feature_dim=1, latent_dim=n, noise=noise, init_variance=1.0,
                       batch_shape=(1,), generator=torch.Generator().manual_seed(0), dtype=DT)
    loss = PePPERLoss(pol)
    for _ in range(300):
        loss.em_step(td)
    truth = W_true @ W_true.T + torch.diag(D_true)
    est = pol.action_covariance[0].detach()
    assert torch.allclose(pol.M.detach().squeeze(), torch.full((d,), 1.5, dtype=DT), atol=0.05)
    assert (est - truth).abs().max() / truth.abs().max() < 0.05
    assert torch.allclose(pol.noise_diag[0].detach(), D_true, atol=0.05)


def test_batched_learners_equal_a_loop_over_learners():
    B = (2, 3)
    pol = pepper(B=B)
    td = rollout_batch(pol, H=10, T=4)
    singles = []
    for i in range(2):
        for j in range(3):
            one = PePPERPolicy(action_dim=5, feature_dim=3, latent_dim=2, init_variance=0.3, dtype=DT)
            with torch.no_grad():
                for name, p in one.named_parameters():
                    p.copy_(getattr(pol, name)[i, j])
            PePPERLoss(one, elites=5).em_step(td[i, j])
            singles.append(one)
    PePPERLoss(pol, elites=5).em_step(td)
    for idx, one in enumerate(singles):
        i, j = divmod(idx, 3)
        for name, p in one.named_parameters():
            assert torch.allclose(getattr(pol, name)[i, j], p, atol=1e-10, rtol=0), name


@pytest.mark.parametrize("space", ["action", "parameter"])
def test_under_random_selection_the_old_mean_keeps_the_exploration_and_the_midpoint_shrinks_it(space):
    # rewards independent of the exploration (random selection), REPS weights over every
    # rollout, 2000 learners. Measured from the old mean (c = 1, CMA-ES's rank-mu centre)
    # the residuals' scatter is unbiased: what the new W W^T + D loses on average is EM's own
    # fit of W to few effective samples, and it shrinks as they grow; from the midpoint
    # (c = 0.5) the mean step's share (1 - c^2) / mu_eff of the scatter is lost on top
    def size_ratio(centre, H):
        pol = pepper(B=(2000,), n=2)
        loss = PePPERLoss(pol, weighting="reps", epsilon=1.0, exploration_centre=centre, space=space,
                          variance_floor=0.0)
        before = loss.exploration_variance().detach()
        out = loss.em_step(rollout_batch(pol, H=H, T=6, seed=1))
        return float((loss.exploration_variance().detach() / before).mean()), float(out["ess"].mean())

    (old, mu_eff), (mid, _), (old_many, _) = size_ratio(1.0, 12), size_ratio(0.5, 12), size_ratio(1.0, 48)
    assert 1 - old < 0.12 and 1 - old_many < (1 - old) / 2, (old, old_many)  # standard errors ~0.01
    assert mid < old * (1 - 0.5 * 0.75 / mu_eff), (old, mid, mu_eff)
