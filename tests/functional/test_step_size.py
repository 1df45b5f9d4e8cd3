"""Cumulative step-size adaptation (functional/step_size.py, PePPERLoss(step_size="csa")): the
null distribution of the per-step mean update by Monte Carlo, its weighted-average special
case, the path's verdicts, the loss's scaling, the checkpointed path, and the errors."""

import copy

import pytest
import torch
from tensordict import TensorDict

import torch_pepper.functional as F
from torch_pepper import PePPERLoss, PePPERPolicy
from torch_pepper.search.em import PePPERSearch

torch.set_num_threads(1)
F64 = torch.float64


def test_the_whitened_mean_step_is_standard_normal_under_random_selection():
    # 4000 independent learners: per-step weights that differ between steps (so the mean
    # update is no weighted average of Theta), drawn independently of the exploration
    g = torch.Generator().manual_seed(0)
    L, k, T, d, p, n = 4000, 5, 6, 2, 3, 1
    phi = torch.rand(T, p, generator=g, dtype=F64) + 0.1
    W = torch.randn(L, d, n, generator=g, dtype=F64)
    D = torch.rand(L, d, generator=g, dtype=F64) + 0.2
    S = W @ W.transpose(-1, -2) + torch.diag_embed(D)
    E = torch.linalg.cholesky(S).unsqueeze(1) @ torch.randn(L, k, d, p, generator=g, dtype=F64)  # columns ~ N(0, S)
    M0 = torch.randn(L, d, p, generator=g, dtype=F64)
    theta = M0.unsqueeze(1) + E
    a = torch.einsum("lkdp,tp->lktd", theta, phi).reshape(L, k * T, d)
    Q = torch.rand(L, k * T, generator=g, dtype=F64) ** 3  # concentrated, step by step
    phis = phi.expand(L, k, T, p).reshape(L, k * T, p)
    dM = F.mean_update(a, phis, Q) - M0
    Z = F.whitened_mean_step(dM, W, D, F.mean_step_null(phis, Q, k))
    flat = Z.reshape(L, d * p)
    assert flat.mean(0).abs().max() < 0.06  # 4000 draws: standard error 0.016
    cov = flat.T @ flat / L
    assert (cov - torch.eye(d * p, dtype=F64)).abs().max() < 0.1, cov
    # CMA's null for a weighted average of Theta (V = 1 / mu_eff of the rollouts' total
    # weights) does not fit the per-step update: its whitened steps are far from unit variance
    q = Q.reshape(L, k, T).sum(-1)
    mu_eff = F.effective_sample_size(q)
    naive = (mu_eff.sqrt()[:, None, None] * (torch.linalg.inv(torch.linalg.cholesky(S)) @ dM)).reshape(L, -1)
    assert ((naive.T @ naive / L).diagonal() - 1).abs().max() > 0.3


def test_episode_weights_with_shared_features_give_cmas_one_over_mu_eff():
    g = torch.Generator().manual_seed(1)
    k, T, p = 6, 5, 3
    phi = torch.rand(T, p, generator=g, dtype=F64).expand(k, T, p).reshape(k * T, p)
    q = torch.rand(k, generator=g, dtype=F64)
    Q = (q.unsqueeze(-1) * torch.rand(T, generator=g, dtype=F64)).reshape(k * T)  # q_h times one step profile
    V = F.mean_step_null(phi, Q, k)
    assert torch.allclose(V, (q * q).sum() / q.sum() ** 2 * torch.eye(p, dtype=F64), atol=1e-10)


def test_the_path_widens_for_steps_that_agree_and_narrows_for_steps_that_cancel():
    mu = torch.tensor([5.0], dtype=F64)
    same, alternating = torch.zeros(1, 3, 2, dtype=F64), torch.zeros(1, 3, 2, dtype=F64)
    step = torch.full((1, 3, 2), 1.5, dtype=F64)  # |Z| = 3.7, above E|N(0, I_6)| = 2.35
    for i in range(10):
        same, up = F.csa_step(same, step, mu)
        alternating, down = F.csa_step(alternating, step if i % 2 == 0 else -step, mu)
    assert up > 0.5 and down < -0.04  # measured 0.59 and -0.053 after 10 steps
    c, damping = F.csa_constants(6, mu)
    assert torch.allclose(c, torch.tensor([7 / 16], dtype=F64))


def batch(g, B, H=8, T=5, d=3, p=2):
    phi = torch.rand(B, H, T, p, generator=g, dtype=F64)
    return TensorDict({"features": phi, "action": torch.randn(B, H, T, d, generator=g, dtype=F64),
                       ("next", "reward"): torch.randn(B, H, T, 1, generator=g, dtype=F64)}, batch_size=[B, H, T])


def test_the_loss_scales_the_plain_update_and_checkpoints_its_path():
    g = torch.Generator().manual_seed(2)
    pol = PePPERPolicy(action_dim=3, feature_dim=2, latent_dim=2, batch_shape=(4,), dtype=F64, generator=g)
    state = {k: v.clone() for k, v in pol.state_dict().items()}
    td = batch(g, 4)
    kw = dict(weighting="reps", credit="features", exploration_centre=0.5, variance_floor=1e-12)
    PePPERLoss(pol, **kw).em_step(td)
    plain = (pol.M.detach().clone(), pol.W.detach().clone(), pol.D.detach().clone())
    pol.load_state_dict(state)
    loss = PePPERLoss(pol, step_size="csa", **kw)
    loss.em_step(td)
    assert torch.equal(pol.M.detach(), plain[0])  # the mean is EM's
    f = pol.W.detach() / plain[1]  # one factor per learner, W by f and D by f^2
    assert torch.allclose(f, f[:, :1, :1].expand_as(f), rtol=1e-12)
    assert torch.allclose(pol.D.detach() / plain[2], (f[:, 0, :1] ** 2).expand(4, 3), rtol=1e-12)
    assert not torch.allclose(f, torch.ones_like(f))
    assert loss.step_path.shape == (4, 3, 2)
    # the path travels with the search's checkpoint: a restored search repeats the next update
    search = PePPERSearch(pol, loss, rollouts=8, generator=torch.Generator().manual_seed(3))
    saved = copy.deepcopy(search.state_dict())  # a checkpoint is a copy (the runner saves it to disk)
    td2 = batch(g, 4)
    search.tell(td2)
    after = [x.detach().clone() for x in (pol.M, pol.W, pol.D)]
    fresh = PePPERPolicy(action_dim=3, feature_dim=2, latent_dim=2, batch_shape=(4,), dtype=F64)
    restored = PePPERSearch(fresh, PePPERLoss(fresh, step_size="csa", **kw), rollouts=8,
                            generator=torch.Generator())
    restored.load_state_dict(saved)
    restored.tell(td2)
    for x, y in zip(after, (fresh.M, fresh.W, fresh.D)):
        assert torch.equal(x, y.detach())


def test_errors():
    pol = PePPERPolicy(action_dim=2, feature_dim=1, latent_dim=1)
    with pytest.raises(ValueError, match="step_size must be None or 'csa'"):
        PePPERLoss(pol, step_size="cma")
    with pytest.raises(ValueError, match="choose one step control"):
        PePPERLoss(pol, step_size="csa", kl_bound=1.0)


def mirrored_steps(L, k, T, d, p, n, g, tied=False):
    """``L`` learners' mean steps from ``k`` mirrored pairs (rows ``h`` and ``h + k``), per-step
    weights drawn independently of the exploration (the same within a pair if ``tied``)."""
    phi = torch.rand(T, p, generator=g, dtype=F64) + 0.1
    W = torch.randn(L, d, n, generator=g, dtype=F64)
    D = torch.rand(L, d, generator=g, dtype=F64) + 0.2
    S = W @ W.transpose(-1, -2) + torch.diag_embed(D)
    X = torch.linalg.cholesky(S).unsqueeze(1) @ torch.randn(L, k, d, p, generator=g, dtype=F64)
    M0 = torch.randn(L, d, p, generator=g, dtype=F64)
    theta = M0.unsqueeze(1) + torch.cat([X, -X], 1)  # (L, 2k, d, p)
    a = torch.einsum("lkdp,tp->lktd", theta, phi).reshape(L, 2 * k * T, d)
    Q = torch.rand(L, k, T, generator=g, dtype=F64) ** 3
    Q = torch.cat([Q, Q if tied else torch.rand(L, k, T, generator=g, dtype=F64) ** 3], 1).reshape(L, -1)
    phis = phi.expand(L, 2 * k, T, p).reshape(L, 2 * k * T, p)
    order = torch.stack([torch.randperm(2 * k, generator=g) for _ in range(L)])  # as a selection sorts them
    pairing = F.mirrored_pairing(order, 2 * k)
    keep = lambda x: x.reshape(L, 2 * k, T, *x.shape[2:]).gather(  # noqa: E731
        1, order.view(L, 2 * k, *([1] * (x.dim() - 1))).expand(L, 2 * k, T, *x.shape[2:])).reshape(x.shape)
    dM = F.mean_update(keep(a), keep(phis), keep(Q)) - M0
    return dM, W, D, keep(phis), keep(Q), pairing


def test_mirrored_pairs_have_their_own_null_and_their_whitened_step_is_standard_normal():
    g = torch.Generator().manual_seed(4)
    L, k = 4000, 4
    dM, W, D, phi, Q, pairing = mirrored_steps(L, k, 6, 2, 3, 1, g)
    V, scale = F.mirrored_mean_step_null(phi, Q, 2 * k, pairing)
    assert torch.equal(V, F.mean_step_null(phi, Q, 2 * k, pairing))
    assert torch.equal(scale, torch.linalg.eigvalsh(F.mean_step_null(phi, Q, 2 * k))[..., -1])
    Z = F.whitened_mean_step(dM, W, D, V, scale=scale).reshape(L, -1)
    assert Z.mean(0).abs().max() < 0.06
    assert (Z.T @ Z / L - torch.eye(6, dtype=F64)).abs().max() < 0.1
    # nothing here is uninformative: the same as plain whitening by V^-1/2
    assert torch.allclose(Z, F.whitened_mean_step(dM, W, D, V).reshape(L, -1), atol=1e-9)
    # the independent rollouts' null overstates a mirrored step's spread
    naive = F.whitened_mean_step(dM, W, D, F.mean_step_null(phi, Q, 2 * k)).reshape(L, -1)
    assert (naive.T @ naive / L).diagonal().mean() < 0.8  # measured 0.64


def test_where_both_rollouts_of_every_pair_weigh_the_same_the_step_is_drawn_from_the_null():
    g = torch.Generator().manual_seed(5)
    L, k = 4000, 3
    dM, W, D, phi, Q, pairing = mirrored_steps(L, k, 5, 2, 2, 1, g, tied=True)
    assert dM.abs().max() < 1e-12  # tied pairs cannot move the mean
    V, scale = F.mirrored_mean_step_null(phi, Q, 2 * k, pairing)
    assert (torch.linalg.eigvalsh(V)[..., -1] < 1e-20 * scale).all()
    Z = F.whitened_mean_step(dM, W, D, V, scale=scale, generator=torch.Generator().manual_seed(0)).reshape(L, -1)
    assert torch.isfinite(Z).all()
    assert (Z.T @ Z / L - torch.eye(4, dtype=F64)).abs().max() < 0.1  # the path's null: neither longer nor shorter
    plain = F.whitened_mean_step(dM, W, D, V)  # without the scale, rounding noise blown up by 1e4 or more
    assert not torch.allclose(plain.reshape(L, -1).T @ plain.reshape(L, -1) / L, torch.eye(4, dtype=F64), atol=0.1)


def test_a_mirrored_search_draws_pairs_through_the_mean_and_survives_tied_pairs():
    g = torch.Generator().manual_seed(6)
    pol = PePPERPolicy(action_dim=3, feature_dim=2, latent_dim=2, batch_shape=(4,), dtype=F64, generator=g)
    kw = dict(weighting="reps", credit="episode", exploration_centre=1.0, step_size="csa", variance_floor=1e-12)
    search = PePPERSearch(pol, PePPERLoss(pol, generator=g, **kw), rollouts=8, generator=g,
                          mirrored=True)
    theta = search.ask()
    assert torch.allclose(theta[:, :4] + theta[:, 4:], 2 * pol.M.detach().unsqueeze(1), atol=1e-12)
    assert not torch.allclose(theta[:, :4], theta[:, 1:5])
    phi = torch.ones(4, 8, 5, 2, dtype=F64)  # shared features and equal rewards: every pair tied
    td = TensorDict({"features": phi, "action": torch.einsum("bhdp,bhtp->bhtd", theta, phi),
                     ("next", "reward"): torch.ones(4, 8, 5, 1, dtype=F64)}, batch_size=[4, 8, 5])
    for _ in range(3):
        search.tell(td)
        assert torch.isfinite(pol.W).all() and torch.isfinite(pol.D).all()
    odd = PePPERSearch(pol, search.loss, rollouts=7, generator=g, mirrored=True).ask()  # 3 pairs and one draw
    assert torch.allclose(odd[:, :3] + odd[:, 4:], 2 * pol.M.detach().unsqueeze(1), atol=1e-12)
    assert torch.equal(F.mirrored_pairing(torch.arange(7), 7).abs().sum(-1), torch.tensor([2.0, 2, 2, 1], dtype=F64))
