"""Beyond the thesis: REPS weighting, the automatic latent dimension, pepper-adaptive."""

import math

import pytest
import torch
from tensordict import TensorDict

from torch_pepper import PePPERLoss, PePPERPolicy, PoWERLoss, PoWERPolicy
from torch_pepper import functional as F
from torch_pepper.experiment import RunConfig, run_task
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)
DT = torch.float64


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


def test_reps_weighting_in_the_loss_is_invariant_to_reward_shift():
    """REPS sees signed returns: adding a constant to every reward changes nothing."""
    results = []
    for shift in (0.0, -123.0):
        pol = PePPERPolicy(action_dim=4, feature_dim=3, latent_dim=2, generator=torch.Generator().manual_seed(1), dtype=DT)
        g = torch.Generator().manual_seed(2)
        theta = pol.sample_theta(20, g).detach()
        phi = torch.rand(20, 5, 3, generator=g, dtype=DT)
        td = TensorDict({"features": phi, "action": pol(phi, theta).detach(),
                         ("next", "reward"): torch.randn(20, 5, 1, generator=g, dtype=DT) + shift}, batch_size=[20, 5])
        PePPERLoss(pol, weighting="reps", epsilon=0.7).em_step(td)
        results.append(pol.M.detach().clone())
    assert torch.allclose(results[0], results[1], atol=1e-10)
    with pytest.raises(ValueError, match="REPS chooses its own temperature"):
        PePPERLoss(pol, weighting="reps", temperature=1.0)


def test_prune_and_grow_keep_the_exploration_trace():
    g = torch.Generator().manual_seed(3)
    W = torch.randn(5, 10, 4, generator=g, dtype=DT)
    W[..., 3] = 0  # one free column per learner
    D = torch.rand(5, 10, generator=g, dtype=DT) + 0.1
    trace = lambda W, D: (W * W).sum((-1, -2)) + D.sum(-1)  # noqa: E731
    which = torch.tensor([True, False, True, True, False])
    W2, D2 = F.prune_latent_column(W, D, which)
    assert torch.allclose(trace(W2, D2), trace(W, D), rtol=1e-12)
    active = lambda W: ((W * W).sum(-2) > 0).sum(-1)  # noqa: E731
    assert torch.equal(active(W2), active(W) - which.long())
    # the weakest column went
    var = (W * W).sum(-2)
    weakest = torch.where(var > 0, var, torch.inf).argmin(-1)
    assert ((W2 * W2).sum(-2)[which, weakest[which]] == 0).all()
    W3, D3 = F.grow_latent_column(W2, D2, torch.ones(5, dtype=torch.bool), 0.25, g)
    assert torch.allclose(trace(W3, D3), trace(W, D), rtol=1e-12)
    assert torch.equal(active(W3), active(W2) + 1)


def test_auto_latent_dim_recovers_a_planted_rank():
    g = torch.Generator().manual_seed(4)
    d, rank, N = 8, 2, 20_000
    W_true = torch.randn(d, rank, generator=g, dtype=DT)
    a = torch.randn(N, rank, generator=g, dtype=DT) @ W_true.T + 0.2 * torch.randn(N, d, generator=g, dtype=DT)
    td = TensorDict({"features": torch.ones(1, N, 1, 1, dtype=DT), "action": a.reshape(1, N, 1, d),
                     ("next", "reward"): torch.ones(1, N, 1, 1, dtype=DT)}, batch_size=[1, N, 1])
    pol = PePPERPolicy(action_dim=d, feature_dim=1, latent_dim="auto", init_variance=1.0, batch_shape=(1,),
                       generator=torch.Generator().manual_seed(0), dtype=DT)
    assert pol.active_latent_dims.item() == d
    loss = PePPERLoss(pol, generator=torch.Generator().manual_seed(5))
    dims = []
    for _ in range(120):
        loss.em_step(td)
        dims.append(pol.active_latent_dims.item())
    assert dims[-1] == rank and all(x == rank for x in dims[-30:])
    # the kept columns span the planted subspace
    W = pol.W.detach()[0]
    U = torch.linalg.qr(W[:, (W * W).sum(0) > 0]).Q
    U_true = torch.linalg.qr(W_true).Q
    assert (U @ U.T - U_true @ U_true.T).abs().max() < 0.02
    assert torch.allclose(pol.noise_diag[0].detach(), torch.full((d,), 0.04, dtype=DT), atol=0.01)


def test_auto_latent_dim_state_lives_in_the_policy_state_dict():
    """The cooldown is checkpointed with the policy: a reloaded copy continues identically."""
    from torch_pepper import LatentDimRule

    g = torch.Generator().manual_seed(12)
    d, N = 6, 2000
    a = torch.randn(N, 1, generator=g, dtype=DT) @ torch.randn(1, d, generator=g, dtype=DT)
    a = a + 0.2 * torch.randn(N, d, generator=g, dtype=DT)  # rank 1 plus noise
    td = TensorDict({"features": torch.ones(1, N, 1, 1, dtype=DT), "action": a.reshape(1, N, 1, d),
                     ("next", "reward"): torch.ones(1, N, 1, 1, dtype=DT)}, batch_size=[1, N, 1])
    rule = LatentDimRule(patience=3)

    def make():
        return PePPERPolicy(action_dim=d, feature_dim=1, latent_dim="auto", init_variance=1.0, batch_shape=(1,),
                            generator=torch.Generator().manual_seed(0), dtype=DT, latent_rule=rule)

    pol = make()
    assert pol.latent_adapter.rule == rule and "latent_adapter.cooldown" in pol.state_dict()
    loss = PePPERLoss(pol, generator=torch.Generator().manual_seed(5))
    loss.em_step(td)  # the first update prunes a column and starts the cooldown
    assert pol.latent_adapter.cooldown.item() == 3 and pol.active_latent_dims.item() == d - 1
    copy = make()
    copy.load_state_dict(pol.state_dict())
    assert copy.latent_adapter.cooldown.item() == 3
    copy_loss = PePPERLoss(copy, generator=torch.Generator().manual_seed(5))
    copy_loss.generator.set_state(loss.generator.get_state())
    for _ in range(8):  # the cooldown holds the next prune for 3 iterations in both
        loss.em_step(td)
        copy_loss.em_step(td)
        assert torch.equal(pol.W, copy.W) and torch.equal(pol.latent_adapter.cooldown, copy.latent_adapter.cooldown)
    assert pol.active_latent_dims.item() < d - 1
    with pytest.raises(ValueError, match="prune_share"):
        LatentDimRule(prune_share=0.9)


def test_pepper_adaptive_repeats_exactly_and_learns_faster(tmp_path):
    cfg = RunConfig(algos=["pepper", "pepper-adaptive"], trials=4, iterations=30, rollouts=50, elites=25,
                    latent_dim=11, init_variance=15 * (math.pi / 180) ** 2)
    first = run_task(make_task(), cfg, tmp_path / "a", progress=False)["algorithms"]
    again = run_task(make_task(), cfg, tmp_path / "b", progress=False)["algorithms"]
    assert first["pepper-adaptive"]["return_mean"] == again["pepper-adaptive"]["return_mean"]
    assert first["pepper-adaptive"]["credit"] == "features" and "credit" not in first["pepper"]
    # feature credit (the arm is kinematic): ~43 of 50 at iteration 30; episode credit gets ~15
    assert first["pepper-adaptive"]["return_mean"][30] > 35.0
    assert first["pepper-adaptive"]["return_mean"][30] > first["pepper"]["return_mean"][30] + 15.0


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


def test_feature_credit_spans_immediate_reward_to_episode_return():
    g = torch.Generator().manual_seed(7)
    r = torch.randn(2, 5, 6, generator=g, dtype=DT)
    one_hot = torch.eye(6, dtype=DT).expand(2, 5, 6, 6) * 3.0  # each step its own feature
    assert torch.allclose(F.feature_credit(r, one_hot), r, atol=1e-12)
    same = torch.rand(2, 5, 1, 4, generator=g, dtype=DT).expand(2, 5, 6, 4)  # one feature vector
    assert torch.allclose(F.feature_credit(r, same), r.sum(-1, keepdim=True).expand_as(r), atol=1e-12)
    phi = torch.rand(2, 5, 6, 4, generator=g, dtype=DT)
    u = phi / phi.norm(dim=-1, keepdim=True)
    loop = torch.stack([(r * (u * u[..., t : t + 1, :]).sum(-1)).sum(-1) for t in range(6)], -1)
    assert torch.allclose(F.feature_credit(r, phi), loop, atol=1e-12)
    mask = torch.ones(2, 5, 6, dtype=torch.bool)
    mask[..., 4:] = False
    # masked steps give no credit: the valid steps get what a 4-step episode gives them
    assert torch.allclose(F.feature_credit(r, phi, mask)[..., :4], F.feature_credit(r[..., :4], phi[..., :4, :]), atol=1e-12)


def _credit_batch(phi, g):
    pol = PePPERPolicy(action_dim=3, feature_dim=phi.shape[-1], latent_dim=2, generator=torch.Generator().manual_seed(8), dtype=DT)
    theta = pol.sample_theta(phi.shape[0], g).detach()
    td = TensorDict({"features": phi, "action": pol(phi, theta).detach(),
                     ("next", "reward"): torch.randn(*phi.shape[:2], 1, generator=g, dtype=DT)}, batch_size=phi.shape[:2])
    return pol, td


def test_feature_credit_with_one_shared_feature_vector_is_episode_reps():
    """If every step has the same features, each step's credit is the episode return: same update."""
    g = torch.Generator().manual_seed(9)
    phi = torch.rand(16, 1, 3, generator=g, dtype=DT).expand(16, 7, 3).contiguous()
    results = []
    for credit in ("episode", "features"):
        pol, td = _credit_batch(phi, torch.Generator().manual_seed(10))
        PePPERLoss(pol, weighting="reps", epsilon=0.6, credit=credit).em_step(td)
        results.append((pol.M.detach().clone(), pol.W.detach().clone(), pol.D.detach().clone()))
    for x, y in zip(*results):
        assert torch.allclose(x, y, atol=1e-10)
    covs = []
    for credit in ("episode", "features"):  # PoWER takes the same credit
        _, td = _credit_batch(phi, torch.Generator().manual_seed(10))
        pol = PoWERPolicy(action_dim=3, feature_dim=3, covariance="joint", dtype=DT)
        PoWERLoss(pol, weighting="reps", epsilon=0.6, credit=credit).em_step(td)
        covs.append((pol.M.detach().clone(), pol.S.detach().clone()))
    for x, y in zip(*covs):
        assert torch.allclose(x, y, atol=1e-10)


def test_feature_credit_weights_each_step_by_its_own_reward():
    """One-hot features: column t of the new mean is the REPS(r_t)-weighted mean of the actions at t."""
    g = torch.Generator().manual_seed(11)
    H, T = 20, 4
    phi = torch.eye(T, dtype=DT).expand(H, T, T).contiguous()
    pol, td = _credit_batch(phi, g)
    PePPERLoss(pol, weighting="reps", epsilon=0.5, credit="features").em_step(td)
    r, a = td["next", "reward"][..., 0], td["action"]
    for t in range(T):
        w = F.reps_weights(r[:, t], 0.5)
        assert torch.allclose(pol.M.detach()[:, t], (w[:, None] * a[:, t]).sum(0) / w.sum(), atol=1e-10)
    with pytest.raises(ValueError, match="credit='features' is a REPS weighting"):
        PePPERLoss(pol, credit="features")
    with pytest.raises(ValueError, match="credit must be"):
        PePPERLoss(pol, weighting="reps", credit="future")
