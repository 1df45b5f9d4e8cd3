"""PePPER's step control (functional/trust_region.py, PePPERLoss(kl_bound=, entropy_loss=)):
the KL and log-det against dense torch.distributions, the regularised update's two ends
against the plain update, the bounds after every update in both spaces, batch against loop,
a slack bound giving back the plain update bit for bit, and the errors."""

import math

import pytest
import torch
from tensordict import TensorDict
from torch.distributions import LowRankMultivariateNormal, kl_divergence

import torch_pepper.functional as F
from torch_pepper import PePPERLoss, PePPERPolicy

torch.set_num_threads(1)
F64 = torch.float64


def random_params(g, B=3, d=5, p=4, n=2, iso=False):
    M = torch.randn(B, d, p, generator=g, dtype=F64)
    W = torch.randn(B, d, n, generator=g, dtype=F64)
    D = torch.rand(B, 1 if iso else d, generator=g, dtype=F64) + 0.1
    return M, W, D


def test_logdet_and_kl_equal_the_dense_distributions():
    g = torch.Generator().manual_seed(0)
    M0, W0, D0 = random_params(g)
    M1, W1, D1 = random_params(g, n=3)  # another latent dim
    dense = W0 @ W0.transpose(-1, -2) + torch.diag_embed(D0)
    assert torch.allclose(F.lowrank_logdet(W0, D0), torch.logdet(dense), atol=1e-12)
    p = M0.shape[-1]
    per_column = [kl_divergence(LowRankMultivariateNormal(M1[..., j], W1, D1),
                                LowRankMultivariateNormal(M0[..., j], W0, D0)) for j in range(p)]
    assert torch.allclose(F.pepper_kl(M1, W1, D1, M0, W0, D0), sum(per_column), atol=1e-10)
    # the action-space metric: the weighted mean over steps of the KL of N(M phi_t, |phi_t|^2 S)
    phi = torch.rand(6, p, generator=g, dtype=F64)
    q = torch.rand(6, generator=g, dtype=F64)
    q = q / q.sum()
    u = phi / phi.norm(dim=-1, keepdim=True)
    G = torch.einsum("t,tp,tq->pq", q, u, u)
    per_step = [kl_divergence(LowRankMultivariateNormal(M1 @ phi[t], phi[t].norm() * W1, phi[t].dot(phi[t]) * D1),
                              LowRankMultivariateNormal(M0 @ phi[t], phi[t].norm() * W0, phi[t].dot(phi[t]) * D0))
                for t in range(6)]
    assert torch.allclose(F.pepper_kl(M1, W1, D1, M0, W0, D0, G), sum(q[t] * per_step[t] for t in range(6)),
                          atol=1e-10)
    iso = random_params(g, iso=True)
    full = iso[2].expand(-1, 5)
    assert torch.allclose(F.pepper_kl(*iso, M0, W0, D0), F.pepper_kl(iso[0], iso[1], full, M0, W0, D0), atol=1e-12)
    assert torch.allclose(F.pepper_entropy(W0, D0, p),
                          sum(LowRankMultivariateNormal(M0[..., j], W0, D0).entropy() for j in range(p)), atol=1e-10)


def batch(g, B=3, H=8, T=6, d=5, p=4):
    phi = torch.rand(B, H, T, p, generator=g, dtype=F64)
    return TensorDict({"features": phi, "action": torch.randn(B, H, T, d, generator=g, dtype=F64),
                       ("next", "reward"): torch.rand(B, H, T, 1, generator=g, dtype=F64)}, batch_size=[B, H, T])


def policy(g, B=3, d=5, p=4, n=2, noise="diagonal"):
    pol = PePPERPolicy(action_dim=d, feature_dim=p, latent_dim=n, noise=noise, batch_shape=(B,), dtype=F64,
                       init_variance=0.3, generator=g)
    with torch.no_grad():
        pol.M.copy_(torch.randn(B, d, p, generator=g, dtype=F64))
    return pol


def test_a_float32_exploration_its_dtype_cannot_resolve_gets_a_clear_error():
    """D at 1e-12 against nearly collinear W ~ 1e-2: float32 rounds I + W^T D^-1 W to an
    indefinite matrix; the KL and entropy say so, and what to do, instead of a bare LinAlgError."""
    g = torch.Generator().manual_seed(0)
    W = 1e-2 * torch.randn(8, 26, 4, generator=g, dtype=torch.float64)
    W[..., -1] = W[..., 0] + 1e-7 * torch.randn(8, 26, generator=g, dtype=torch.float64)
    D = torch.full((8, 26), 1e-12, dtype=torch.float64)
    assert torch.isfinite(F.lowrank_logdet(W, D)).all()  # float64 resolves it
    with pytest.raises(RuntimeError, match="raise variance_floor, or run the search in float64"):
        F.lowrank_logdet(W.float(), D.float())


@pytest.mark.parametrize("centre,estep,noise", [(0.0, "new-mean", "diagonal"), (0.5, "new-mean", "diagonal"),
                                               (0.5, "old-mean", "diagonal"), (0.0, "new-mean", "isotropic")])
def test_the_regularised_update_ends_in_the_plain_update_and_the_old_distribution(centre, estep, noise):
    g = torch.Generator().manual_seed(1)
    pol = policy(g, noise=noise)
    old = tuple(x.detach().clone() for x in (pol.M, pol.W, pol.D))
    td = batch(g)
    loss = PePPERLoss(pol, elites=5, exploration_centre=centre, estep=estep, variance_floor=0.0)
    b = loss.prepare(td)
    loss.em_step(td)
    plain = (pol.M.detach(), pol.W.detach(), pol.D.detach())
    m = F.em_moments(b.a, b.phi, b.Q)
    kw = dict(centre=centre, estep_at_old_mean=estep == "old-mean", isotropic=noise == "isotropic")
    at0 = F.regularised_update(m, torch.zeros(3, dtype=F64), plain[0], *old, **kw)
    at1 = F.regularised_update(m, torch.ones(3, dtype=F64), plain[0], *old, **kw)
    for x, y, z in zip(at0, plain, old):
        assert torch.allclose(x, y, atol=1e-10)
    for x, z in zip(at1, old):
        assert torch.allclose(x, z, atol=1e-10)
    # between the ends the mean is the convex combination, and the KL falls towards 0
    half = F.regularised_update(m, torch.full((3,), 0.5, dtype=F64), plain[0], *old, **kw)
    assert torch.allclose(half[0], 0.5 * (plain[0] + old[0]), atol=1e-12)
    kls = [F.pepper_kl(*F.regularised_update(m, torch.full((3,), a, dtype=F64), plain[0], *old, **kw), *old, m.G)
           for a in (0.0, 0.5, 0.9, 1.0)]
    assert (kls[0] > kls[1]).all() and (kls[1] > kls[2]).all() and torch.allclose(kls[3], torch.zeros(3, dtype=F64),
                                                                                  atol=1e-10)


def test_the_mean_of_the_regularised_update_maximises_the_kl_regularised_likelihood():
    # M_alpha = (1 - alpha) M' + alpha M_old is the stationary point of
    # sum Q log N(a; M phi, |phi|^2 S) - eta KL_G(N(M, S) || N(M_old, S)), eta = alpha sum Q / (1 - alpha)
    g = torch.Generator().manual_seed(2)
    pol = policy(g, B=1)
    M_old, W, D = (x.detach().clone() for x in (pol.M, pol.W, pol.D))
    loss = PePPERLoss(pol, elites=6)
    b = loss.prepare(batch(g, B=1))
    m = F.em_moments(b.a, b.phi, b.Q)
    M_new = F.mean_update(b.a, b.phi, b.Q, M_old)
    alpha = 0.3
    eta = alpha * m.total / (1 - alpha)
    M = ((1 - alpha) * M_new + alpha * M_old).requires_grad_(True)
    objective = F.pepper_marginal_log_likelihood(b.a, b.phi, b.Q, M, W, D) - eta * F.pepper_kl(M, W, D, M_old, W, D,
                                                                                               m.G)
    (grad,) = torch.autograd.grad(objective.sum(), M)
    assert grad.abs().max() < 1e-9 * (1 + m.total.item())


@pytest.mark.parametrize("space", ["action", "parameter"])
@pytest.mark.parametrize("kl_bound,entropy_loss", [(0.05, None), (0.05, 0.01), (None, 0.01)])
def test_the_bounds_hold_after_every_update(space, kl_bound, entropy_loss):
    g = torch.Generator().manual_seed(3)
    B, H, T, d, p = 4, 10, 6, 5, 4
    pol = policy(g, B=B)
    loss = PePPERLoss(pol, weighting="reps", credit="features", exploration_centre=0.5, kl_bound=kl_bound,
                      entropy_loss=entropy_loss, space=space, variance_floor=1e-9)
    phi = torch.rand(T, p, generator=g, dtype=F64)
    target = torch.randn(T, d, generator=g, dtype=F64)
    bound_bit = 0
    for _ in range(8):
        old = tuple(x.detach().clone() for x in (pol.M, pol.W, pol.D))
        theta = pol.sample_theta(H, g)  # (B, H, d, p)
        a = torch.einsum("bhdp,tp->bhtd", theta, phi)
        r = -((a - target) ** 2).sum(-1, keepdim=True)
        td = TensorDict({"features": phi.expand(B, H, T, p), "action": a, ("next", "reward"): r,
                         ("exploration", "theta"): theta.unsqueeze(2).expand(B, H, T, d, p)}, batch_size=[B, H, T])
        b = loss.prepare(td)
        G = F.em_moments(b.a, b.phi, b.Q).G
        loss.em_step(td)
        new = (pol.M.detach(), pol.W.detach(), pol.D.detach())
        if kl_bound is not None:
            kl = F.pepper_kl(*new, *old, G)
            assert (kl <= kl_bound * (1 + 1e-9)).all(), kl
            bound_bit += int((kl > 0.5 * kl_bound).sum())
        if entropy_loss is not None:
            lost = (F.lowrank_logdet(old[1], old[2]) - F.lowrank_logdet(new[1], new[2])) / (2 * d)
            assert (lost <= entropy_loss + 1e-9).all(), lost
    if kl_bound is not None:
        assert bound_bit > 0  # the bound was active, not merely slack


def test_batch_equals_loop_and_a_slack_bound_is_the_plain_update():
    g = torch.Generator().manual_seed(4)
    pol = policy(g, B=3)
    state = {k: v.clone() for k, v in pol.state_dict().items()}
    td = batch(g, B=3)
    PePPERLoss(pol, elites=4, kl_bound=0.02, entropy_loss=0.01).em_step(td)
    batched = [x.detach().clone() for x in (pol.M, pol.W, pol.D)]
    for i in range(3):
        one = PePPERPolicy(action_dim=5, feature_dim=4, latent_dim=2, dtype=F64)
        one.load_state_dict({k: v[i] for k, v in state.items()})
        PePPERLoss(one, elites=4, kl_bound=0.02, entropy_loss=0.01).em_step(td[i])
        for x, y in zip(batched, (one.M, one.W, one.D)):
            assert torch.allclose(x[i], y.detach(), atol=1e-10, rtol=1e-8)
    # slack bounds: the plain update bit for bit
    pol.load_state_dict(state)
    PePPERLoss(pol, elites=4).em_step(td)
    plain = [x.detach().clone() for x in (pol.M, pol.W, pol.D)]
    pol.load_state_dict(state)
    PePPERLoss(pol, elites=4, kl_bound=1e9, entropy_loss=1e9).em_step(td)
    for x, y in zip(plain, (pol.M, pol.W, pol.D)):
        assert torch.equal(x, y.detach())
    assert not torch.allclose(plain[0], batched[0])  # the tight bound did change the update


def test_errors():
    pol = PePPERPolicy(action_dim=2, feature_dim=1, latent_dim=1)
    for bad in (0.0, -1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="kl_bound must be a positive number"):
            PePPERLoss(pol, kl_bound=bad)
        with pytest.raises(ValueError, match="entropy_loss must be a positive number"):
            PePPERLoss(pol, entropy_loss=bad)
    g = torch.Generator().manual_seed(5)
    M, W, D = random_params(g, B=1)
    m = F.EMMoments(Saa=torch.eye(5, dtype=F64)[None], A=torch.zeros(1, 5, 4, dtype=F64),
                    B=torch.eye(4, dtype=F64)[None], total=torch.ones(1, dtype=F64))
    with pytest.raises(ValueError, match="epsilon must be a positive number"):
        F.trust_region_share(m, M, M, W, D, epsilon=-1.0)
    assert math.isclose(float(F.pepper_kl(M, W, D, M, W, D)), 0.0, abs_tol=1e-12)
