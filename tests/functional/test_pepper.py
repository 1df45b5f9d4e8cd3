"""PePPER's closed forms (``functional/pepper.py``): the mean update (stationary, unexcited
features kept, singular systems), the E-step, the W and noise updates."""


import pytest
import torch

from tests.helpers import DT
from torch_pepper import (
    GaussianTimeFeatures,
    PoWERLoss,
    PoWERPolicy,
)
from torch_pepper import functional as F
from torch_pepper.envs import ArmTrackingEnv
from torch_pepper.functional.pepper import (
    EXCITATION_THRESHOLD,
    excited_features,
    feature_excitation,
)

torch.set_num_threads(1)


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


def test_float32_e_step_with_a_variance_floor_far_below_the_exploration_matches_float64():
    """W's columns nearly collinear and D at 1e-12 against W ~ 1e-2: float32's P = I + W^T D^-1 W
    loses the I to rounding (its diagonal ~ 1e9, where float32's spacing is ~ 100), so P's
    Cholesky factor, where LAPACK finds one at all, carries no trace of the I. Those learners
    are computed in float64; an ordinary learner in the same batch keeps float32's own result
    bit for bit."""
    g = torch.Generator().manual_seed(0)
    B, d, n, N = 9, 26, 4, 30
    W = 1e-2 * torch.randn(B, d, n, generator=g, dtype=torch.float64)
    W[:-1, :, -1] = W[:-1, :, 0] + 1e-2 * torch.logspace(-3, -5, B - 1, dtype=torch.float64)[:, None] * torch.randn(
        B - 1, d, generator=g, dtype=torch.float64)
    D = torch.full((B, d), 1e-12, dtype=torch.float64)
    D[-1] = 1e-2  # the ordinary learner
    r = 1e-2 * torch.randn(B, N, d, generator=g, dtype=torch.float64)
    W32, D32, r32 = W.float(), D.float(), r.float()
    # the case exists in every IEEE float32: diag(W^T D^-1 W) > 2^25 (computed in float64, no
    # BLAS involved), so 1 is under half of float32's spacing there and I + W^T D^-1 W rounds
    # to W^T D^-1 W; the E-step's own test (eps * max diag P > E_STEP_ROUNDING) flags exactly
    # those learners
    G_diag = (W32.double() ** 2 / D32.double().unsqueeze(-1)).sum(-2)  # (B, n)
    assert bool((G_diag[:-1] > 2.0**25).all()) and bool((G_diag[-1] < 1.0).all())
    assert bool((torch.tensor(1.0) + G_diag[:-1].float() == G_diag[:-1].float()).all())
    rounding = torch.finfo(torch.float32).eps * (1.0 + G_diag.amax(-1))  # (B,)
    assert bool((rounding[:-1] > F.E_STEP_ROUNDING).all()) and rounding[-1] < 1e-3 * F.E_STEP_ROUNDING
    Ez, C = F.pepper_e_step(r32, W32, D32)
    Ez64, C64 = F.pepper_e_step(r32.double(), W32.double(), D32.double())
    assert Ez.dtype == C.dtype == torch.float32
    assert torch.allclose(Ez.double(), Ez64, rtol=1e-5, atol=1e-6 * Ez64.abs().max())
    assert torch.allclose(C.double(), C64, rtol=1e-5, atol=1e-6)
    # the ordinary learner: float32's result in a batch of the same shape where no learner
    # needs float64 (the same BLAS calls, so bit for bit whatever the CPU picks)
    W_ok, D_ok = W32.clone(), D32.clone()
    W_ok[:-1], D_ok[:-1] = W32[-1], D32[-1]
    plain = F.pepper_e_step(r32, W_ok, D_ok)
    assert torch.equal(Ez[-1], plain[0][-1]) and torch.equal(C[-1], plain[1][-1])


def test_unexcited_feature_keeps_its_old_mean_exactly():
    g = torch.Generator().manual_seed(0)
    phi = torch.rand(2, 40, 4, generator=g, dtype=torch.float64) + 0.1
    phi[..., 2] = 0.0  # no sample reaches feature 2
    a = torch.randn(2, 40, 3, generator=g, dtype=torch.float64)
    Q = torch.rand(2, 40, generator=g, dtype=torch.float64)
    M_old = torch.randn(2, 3, 4, generator=g, dtype=torch.float64)
    M = F.mean_update(a, phi, Q, M_old)
    assert torch.equal(M[..., 2], M_old[..., 2])
    keep = [0, 1, 3]  # the others: the weighted least squares over the reached features
    reduced = F.mean_update(a, phi[..., keep], Q)
    assert torch.allclose(M[..., keep], reduced, atol=1e-10)
    assert excited_features(phi, Q)[..., 2].eq(False).all() and excited_features(phi, Q)[..., keep].all()


def test_a_feature_seen_only_on_masked_steps_or_in_far_tails_is_unexcited():
    g = torch.Generator().manual_seed(1)
    features = GaussianTimeFeatures(8, variance=3.0, spacing=3.0)  # centres 1..22
    phi = features(torch.arange(1, 23, dtype=torch.float64)).expand(5, 22, 8).reshape(110, 8)
    Q = torch.rand(5, 22, generator=g, dtype=torch.float64)
    Q[:, 10:] = 0.0  # every episode ended at step 10: the last centres (19, 22) only by tails
    Q = Q.reshape(110)
    ex = feature_excitation(phi, Q)
    assert ex[-1] < EXCITATION_THRESHOLD < ex[4]  # exp(-(22-10)^2/6) ~ 4e-11 of a reached one
    M_old = torch.full((2, 8), 0.3, dtype=torch.float64)
    M = F.mean_update(torch.randn(110, 2, generator=g, dtype=torch.float64), phi, Q, M_old)
    assert torch.isfinite(M).all()
    assert torch.equal(M[:, -1], M_old[:, -1])


def test_a_duplicated_feature_gives_a_least_squares_solution_without_nan():
    g = torch.Generator().manual_seed(2)
    phi = torch.rand(60, 4, generator=g) + 0.1
    phi[:, 3] = 2.0 * phi[:, 1]  # B is singular with every axis excited
    a = torch.randn(60, 2, generator=g)
    Q = torch.rand(60, generator=g)
    M_old = torch.randn(2, 4, generator=g)
    M = F.mean_update(a, phi, Q, M_old)
    assert torch.isfinite(M).all()
    # stationary: the weighted residuals are orthogonal to the features ...
    w, _ = F.feature_weights(Q, phi)
    grad = (a - phi @ M.T).T @ (w.unsqueeze(-1) * phi)  # sum w (a - M phi) phi^T
    assert grad.abs().max() < 1e-4 * (a.T @ (w.unsqueeze(-1) * phi)).abs().max()
    # ... and the direction the data cannot see (M_1 + 2c, M_3 - c leave M phi unchanged)
    # keeps its old component: M_1 - 2 M_3 (in the unit-diagonal scaling, phi_3 = 2 phi_1)
    assert torch.allclose(M[:, 1] - 2.0 * M[:, 3], M_old[:, 1] - 2.0 * M_old[:, 3], atol=1e-4)
    assert not torch.allclose(M[:, 1] + 2.0 * M[:, 3], M_old[:, 1] + 2.0 * M_old[:, 3], atol=1e-2)


def test_every_feature_excited_is_the_exact_solve_whatever_the_old_mean():
    """The thesis's arm: its time features (19 bumps, centres 1..55, over 50 steps) with
    reward-to-go weights never leave the exact solve (the old mean plays no part in it)."""
    env = ArmTrackingEnv(batch_size=(3, 50))
    pol = PoWERPolicy(action_dim=26, feature_dim=19, covariance="diagonal", batch_shape=(3,))
    loss = PoWERLoss(pol, elites=25)
    batch = loss.prepare(env.episode(pol.sample_theta(50, torch.Generator().manual_seed(0))))
    assert feature_excitation(batch.phi, batch.Q).min() > 10 * EXCITATION_THRESHOLD
    exact = F.mean_update(batch.a, batch.phi, batch.Q)
    assert torch.equal(F.mean_update(batch.a, batch.phi, batch.Q, torch.full_like(exact, 1e3)), exact)
