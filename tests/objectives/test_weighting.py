"""The rollouts' weights (``objectives/weighting.py``): REPS, feature credit, the exponential
transform, signed rewards under top-k."""


import pytest
import torch
from tensordict import TensorDict

from tests.helpers import DT, collect, pepper, rollout_batch, small_policy
from torch_pepper import PePPERLoss, PePPERPolicy, PoWERLoss, PoWERPolicy
from torch_pepper import functional as F

torch.set_num_threads(1)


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


def test_signed_rewards_with_top_k_name_both_remedies():
    pol = small_policy()
    (td,) = collect(pol, frames=2 * 3 * 5)
    td["next", "reward"] = td["next", "reward"] - 2.0
    with pytest.raises(ValueError, match="weighting='reps'.*temperature=") as info:
        PePPERLoss(pol, elites=2).em_step(td)
    assert "any sign and scale" in str(info.value) and "cost" in str(info.value)
    PePPERLoss(pol, elites=2, weighting="reps").em_step(td)
    PePPERLoss(pol, elites=2, temperature=1.0).em_step(td)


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
