"""The EM maths: closed forms against autograd, samplers against their moments, batching,
invariances and input checks."""

import math

import pytest
import torch
from tensordict import TensorDict

from torch_pepper import PePPERLoss, PePPERPolicy, PoWERLoss, PoWERPolicy
from torch_pepper import functional as F

torch.set_num_threads(1)
DT = torch.float64


def rollout_batch(policy, H=12, T=6, seed=0, reward_scale=1.0):
    """A synthetic batch [*B, H, T] drawn from the policy, with random positive rewards."""
    g = torch.Generator().manual_seed(seed)
    B = policy.batch_shape
    theta = policy.sample_theta(H, g).detach()
    phi = torch.rand(*B, H, T, policy.feature_dim, generator=g, dtype=DT) + 0.1
    a = policy(phi, theta).detach()
    r = reward_scale * torch.rand(*B, H, T, 1, generator=g, dtype=DT)
    return TensorDict(
        {
            "features": phi,
            "action": a,
            ("next", "reward"): r,
            ("next", "done"): torch.zeros(*B, H, T, 1, dtype=torch.bool),
            ("exploration", "theta"): theta.unsqueeze(-3).expand(*B, H, T, *theta.shape[-2:]),
        },
        batch_size=[*B, H, T],
    )


def pepper(noise="diagonal", B=(), d=5, p=3, n=2, seed=0):
    return PePPERPolicy(
        action_dim=d, feature_dim=p, latent_dim=n, noise=noise, init_variance=0.3,
        batch_shape=B, generator=torch.Generator().manual_seed(seed), dtype=DT,
    )


def power(cov, B=(), d=5, p=3):
    return PoWERPolicy(action_dim=d, feature_dim=p, covariance=cov, init_variance=0.3, batch_shape=B, dtype=DT)


def grads_at_em_result(policy, loss, td):
    loss.em_step(td)
    policy.zero_grad()
    loss(td)["loss_em"].backward()
    return {name: (p.grad, p.detach()) for name, p in policy.named_parameters()}


# --------------------------------------------------------------------- stationarity (autograd)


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


@pytest.mark.parametrize("cov", ["diagonal", "full", "joint"])
def test_power_loss_gradient_vanishes_at_em_step(cov):
    pol = power(cov, B=(3,), p=2)
    td = rollout_batch(pol, H=15)
    loss = PoWERLoss(pol, elites=8, variance_floor=0.0)
    for name, (g, value) in grads_at_em_result(pol, loss, td).items():
        assert g.abs().max() / (1.0 + value.abs().max()) < 1e-8, name


@pytest.mark.parametrize("make", [lambda: pepper(), lambda: power("diagonal"), lambda: power("joint")])
def test_loss_of_a_copy_of_the_consumed_batch_equals_the_loss_of_the_batch(make):
    """The consumed batch is recognised by its content: a clone gets the same E-step statistics."""
    pol = make()
    td = rollout_batch(pol)
    Loss = PePPERLoss if isinstance(pol, PePPERPolicy) else PoWERLoss
    loss = Loss(pol, elites=6)
    fresh = loss(td)["loss_em"]
    loss.em_step(td)
    same, copy = loss(td)["loss_em"], loss(td.clone())["loss_em"]
    assert torch.equal(same, copy)
    other = td.clone()
    other["action"] = other["action"] + 0.01  # different content: a new batch, E-step at the current parameters
    assert not torch.equal(loss(other)["loss_em"], same)
    assert not torch.equal(fresh, same)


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


def test_mean_update_is_stationary_for_any_covariance():
    g = torch.Generator().manual_seed(3)
    N, d, p, n = 40, 4, 3, 2
    a, phi = torch.randn(N, d, generator=g, dtype=DT), torch.rand(N, p, generator=g, dtype=DT) + 0.1
    Q = torch.rand(N, generator=g, dtype=DT)
    W, D = torch.randn(d, n, generator=g, dtype=DT), torch.rand(d, generator=g, dtype=DT) + 0.1
    M = F.mean_update(a, phi, Q).requires_grad_()
    F.pepper_marginal_log_likelihood(a, phi, Q, M, W, D).backward()
    assert M.grad.abs().max() < 1e-9
    # a perturbed mean is worse
    with torch.no_grad():
        worse = F.pepper_marginal_log_likelihood(a, phi, Q, M + 0.01, W, D)
        assert worse < F.pepper_marginal_log_likelihood(a, phi, Q, M, W, D)


@pytest.mark.parametrize("isotropic", [False, True])
def test_w_and_noise_updates_are_stationary_points_of_the_bound(isotropic):
    g = torch.Generator().manual_seed(4)
    N, d, p, n = 50, 6, 3, 2
    r, phi = torch.randn(N, d, generator=g, dtype=DT), torch.rand(N, p, generator=g, dtype=DT) + 0.1
    Q = torch.rand(N, generator=g, dtype=DT)
    W0 = torch.randn(d, n, generator=g, dtype=DT)
    D0 = torch.rand(1 if isotropic else d, generator=g, dtype=DT) + 0.2
    Ez, C = F.pepper_e_step(r, W0, D0)
    w, phi_sq = F.feature_weights(Q, phi)
    S_rr, S_rz, S_zz = F.latent_moments(r, Ez, C, w, phi_sq)
    W = F.pepper_w_update(S_rz, S_zz).requires_grad_()
    D = F.pepper_noise_update(S_rr, S_rz, S_zz, Q, W.detach(), isotropic=isotropic, floor=0.0)
    D = D.requires_grad_()
    assert D.shape == D0.shape
    F.pepper_expected_log_likelihood(r, phi, Q, Ez, C, W, D).backward()
    assert W.grad.abs().max() < 1e-9 and D.grad.abs().max() < 1e-9


def test_power_covariance_is_stationary_point_of_weighted_likelihood():
    g = torch.Generator().manual_seed(5)
    k, d, p = 30, 3, 4
    e, R = torch.randn(k, d, p, generator=g, dtype=DT), torch.rand(k, generator=g, dtype=DT)
    S = F.power_covariance_update(e, R, kind="full", floor=0.0).requires_grad_()
    (R * F.gaussian_log_likelihood(e, S.unsqueeze(0)).sum(-1)).sum().backward()
    assert S.grad.abs().max() < 1e-9
    diag = F.power_covariance_update(e, R, kind="diagonal", floor=0.0)
    assert torch.allclose(diag, torch.diagonal(S.detach(), dim1=-2, dim2=-1), atol=1e-12)


# --------------------------------------------------------------------- moments (Monte Carlo)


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


def test_e_step_equals_gaussian_conditional_from_joint_covariance():
    g = torch.Generator().manual_seed(7)
    d, n, N = 5, 2, 9
    W = torch.randn(d, n, generator=g, dtype=DT)
    D = torch.rand(d, generator=g, dtype=DT) + 0.1
    r = torch.randn(N, d, generator=g, dtype=DT)
    phi_sq = torch.rand(N, generator=g, dtype=DT) + 0.5
    Ez, C = F.pepper_e_step(r, W, D)
    # joint of (z, a - M phi): cov z = |phi|^2 I, cov a = |phi|^2 (W W^T + D), cov(z, a) = |phi|^2 W^T
    Saa = W @ W.T + torch.diag(D)
    mean = (W.T @ torch.linalg.inv(Saa) @ r.T).T  # |phi|^2 cancels
    assert torch.allclose(Ez, mean, atol=1e-12)
    for i in range(N):
        post = phi_sq[i] * (torch.eye(n, dtype=DT) - W.T @ torch.linalg.inv(Saa) @ W)
        assert torch.allclose(phi_sq[i] * C, post, atol=1e-12)


# --------------------------------------------------------------------- planted model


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


# --------------------------------------------------------------------- batching, invariance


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


@pytest.mark.parametrize("make", [lambda: pepper(), lambda: pepper("isotropic"), lambda: power("full"), lambda: power("joint")])
def test_updates_invariant_to_reward_scale(make):
    results = []
    for c in (1.0, 37.5):
        pol = make()
        td = rollout_batch(pol, reward_scale=c)
        (PePPERLoss if isinstance(pol, PePPERPolicy) else PoWERLoss)(pol, elites=6).em_step(td)
        results.append({k: v.detach().clone() for k, v in pol.named_parameters()})
    for k in results[0]:
        assert torch.allclose(results[0][k], results[1][k], atol=1e-12), k


def test_masked_steps_after_done_are_ignored():
    pol = pepper()
    td = rollout_batch(pol, H=8, T=6)
    done = torch.zeros(8, 6, 1, dtype=torch.bool)
    done[0, 2] = True  # rollout 0 ends at step 2
    td.set(("next", "done"), done)
    garbage = td.clone()
    garbage["action"][0, 3:] = 1e6  # steps after the end are padding
    garbage[("next", "reward")][0, 3:] = 1e6
    a, b = pepper(), pepper()
    PePPERLoss(a, elites=5).em_step(td)
    PePPERLoss(b, elites=5).em_step(garbage)
    for (k, p), (_, q) in zip(a.named_parameters(), b.named_parameters()):
        assert torch.allclose(p, q, atol=1e-12), k


def test_exp_reward_transform_survives_huge_costs():
    pol = pepper()
    td = rollout_batch(pol)
    td[("next", "reward")] = -1e5 - 1e3 * td[("next", "reward")]  # costs that underflow exp()
    assert (torch.exp(td[("next", "reward")]) == 0).all()
    out = PePPERLoss(pol, elites=6, temperature=0.01).em_step(td)
    assert torch.isfinite(pol.M).all() and torch.isfinite(pol.W).all()
    assert out["ess"].item() >= 1.0
    # the shift is a common factor: the result equals the transform of the shifted costs
    shifted = td.clone()
    shifted[("next", "reward")] = td[("next", "reward")] + 1e5
    other = pepper()
    PePPERLoss(other, elites=6, temperature=0.01).em_step(shifted)
    assert torch.allclose(pol.M, other.M, atol=1e-10)


# --------------------------------------------------------------------- bad input


def bad(td, key, value):
    td = td.clone()
    td.set(key, value)
    return td


def test_bad_input_raises_clear_errors():
    pol = pepper()
    td = rollout_batch(pol, H=8, T=3)
    loss = PePPERLoss(pol, elites=4)
    r = td[("next", "reward")]
    with pytest.raises(ValueError, match="NaN"):
        loss.em_step(bad(td, ("next", "reward"), torch.where(r > 0.5, math.nan, r)))
    with pytest.raises(ValueError, match="infinite"):
        loss.em_step(bad(td, ("next", "reward"), torch.where(r > 0.5, math.inf, r)))
    with pytest.raises(ValueError, match="negative"):
        loss.em_step(bad(td, ("next", "reward"), r - 0.5))
    with pytest.raises(ValueError, match="all weights are zero"):
        loss.em_step(bad(td, ("next", "reward"), torch.zeros_like(r)))
    with pytest.raises(ValueError, match="more than the 8 rollouts"):
        PePPERLoss(pol, elites=9).em_step(td)
    with pytest.raises(ValueError, match="action has shape"):
        loss.em_step(bad(td, "action", torch.zeros(8, 3, 4, dtype=DT)))
    with pytest.raises(ValueError, match="features have shape"):
        loss.em_step(bad(td, "features", torch.zeros(8, 3, 2, dtype=DT)))
    with pytest.raises(ValueError, match="batch size"):
        loss.em_step(td[0])
    with pytest.raises(ValueError, match="latent_dim"):
        PePPERPolicy(action_dim=3, feature_dim=2, latent_dim=4)
    with pytest.raises(KeyError, match="exploration"):
        PoWERLoss(power("diagonal"), elites=4).em_step(td.exclude(("exploration", "theta")))
    # nothing was written by the failed calls
    assert torch.equal(pol.M, torch.zeros_like(pol.M))
