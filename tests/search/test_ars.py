"""ARS V2-t (Mania, Guy & Recht 2018, Algorithm 2): the update against a plain loop and a
hand-computed case, the antithetic rollouts, the top-b selection, equal returns, the settings
the registry derives, and the errors. Learning a quadratic and exact resume are in
tests/test_peers.py (``ars`` is one of PEERS)."""

import math

import pytest
import torch
from tensordict import TensorDict

from torch_pepper.functional import ars_update
from torch_pepper.search import ARSSearch, make_search

torch.set_num_threads(1)


def one_step_td(returns):
    """Episodes of one step whose reward is the given return: ``[*B, H, 1]``."""
    return TensorDict({("next", "reward"): returns[..., None, None]}, batch_size=[*returns.shape, 1])


def test_ars_update_equals_a_plain_loop():
    g = torch.Generator().manual_seed(0)
    B, N, d, p, b, alpha = 3, 7, 4, 2, 3, 0.3
    mean = torch.randn(B, d, p, generator=g, dtype=torch.float64)
    delta = torch.randn(B, N, d, p, generator=g, dtype=torch.float64)
    rp, rm = torch.randn(B, N, generator=g, dtype=torch.float64), torch.randn(B, N, generator=g, dtype=torch.float64)
    new = ars_update(mean, delta, rp, rm, top=b, step_size=alpha)
    for i in range(B):
        order = sorted(range(N), key=lambda j: max(rp[i, j].item(), rm[i, j].item()), reverse=True)[:b]
        used = [rp[i, j].item() for j in order] + [rm[i, j].item() for j in order]
        mu = sum(used) / len(used)
        sigma = math.sqrt(sum((r - mu) ** 2 for r in used) / len(used))
        step = sum((rp[i, j] - rm[i, j]) * delta[i, j] for j in order)
        assert torch.allclose(new[i], mean[i] + alpha / (b * sigma) * step, rtol=0, atol=1e-12)


def test_ars_update_by_hand():
    # N = 2 directions of a 2 x 1 policy, b = 1: direction 2 has the best return (max(1, 5) = 5)
    M = torch.tensor([[1.0], [2.0]], dtype=torch.float64)
    delta = torch.tensor([[[1.0], [0.0]], [[0.5], [-1.0]]], dtype=torch.float64)
    rp, rm = torch.tensor([4.0, 1.0], dtype=torch.float64), torch.tensor([2.0, 5.0], dtype=torch.float64)
    # used returns (1, 5): sigma_R = 2; step = alpha / (1 * 2) * (1 - 5) * (0.5, -1) = alpha * (-1, 2)
    new = ars_update(M, delta, rp, rm, top=1, step_size=0.25)
    assert torch.allclose(new, torch.tensor([[0.75], [2.5]], dtype=torch.float64), rtol=0, atol=1e-15)


def test_equal_returns_leave_the_mean_unchanged():
    M = torch.randn(2, 3, 2)
    delta = torch.randn(2, 4, 3, 2)
    r = torch.full((2, 4), 7.0)
    new = ars_update(M, delta, r, r.clone(), top=2, step_size=1.0)
    assert torch.equal(new, M)  # sigma_R = 0: no step, no NaN
    search = make_search("ars", action_dim=3, feature_dim=2, batch_shape=(2,), rollouts=8, elites=None,
                         init_variance=0.5)
    search.ask()
    search.tell(one_step_td(torch.zeros(2, 8)))
    assert torch.equal(search.mean, torch.zeros(2, 3, 2))


def test_ask_gives_antithetic_pairs():
    mean0 = torch.randn(2, 3, 4, dtype=torch.float64)
    search = ARSSearch(mean0, init_variance=0.09, rollouts=10, seed=5)
    theta = search.ask()
    assert theta.shape == (2, 10, 3, 4)
    delta = torch.randn(2, 5, 3, 4, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    assert torch.equal(theta[:, :5], mean0.unsqueeze(1) + 0.3 * delta)  # rows 0..N-1: M + nu delta_j
    assert torch.equal(theta[:, 5:], mean0.unsqueeze(1) - 0.3 * delta)  # rows N..H-1: M - nu delta_j
    assert torch.allclose((theta[:, :5] + theta[:, 5:]) / 2, mean0.unsqueeze(1).expand(2, 5, 3, 4), atol=1e-15)


def test_top_b_keeps_only_the_good_direction():
    # returns where only direction 2 of N = 4 is informative: r+ = 10, r- = -10; the others tie at 0
    N, d, p = 4, 2, 3
    search = ARSSearch(torch.zeros(d, p, dtype=torch.float64), init_variance=1.0, rollouts=2 * N, top=1,
                       step_size=1.0, seed=1)
    search.ask()
    delta = search._pending.clone()
    rp, rm = torch.zeros(N, dtype=torch.float64), torch.zeros(N, dtype=torch.float64)
    rp[2], rm[2] = 10.0, -10.0
    search.tell(one_step_td(torch.cat([rp, rm])))
    # b = 1, sigma_R = std(10, -10) = 10: M = 1 / (1 * 10) * 20 * delta_2 = 2 delta_2
    assert torch.allclose(search.mean, 2.0 * delta[2], rtol=0, atol=1e-14)
    # with the minus side the better one the step points the other way
    search.ask()
    delta = search._pending.clone()
    start = search.mean.clone()
    search.tell(one_step_td(torch.cat([-rp, -rm])))
    assert torch.allclose(search.mean, start - 2.0 * delta[2], rtol=0, atol=1e-14)


def test_top_b_ranks_by_the_better_side_of_each_pair():
    # direction 0 has the largest difference but the lowest max; b = 1 must take direction 1
    delta = torch.eye(2, dtype=torch.float64).reshape(2, 2, 1)
    rp, rm = torch.tensor([-1.0, 3.0], dtype=torch.float64), torch.tensor([-9.0, 2.0], dtype=torch.float64)
    new = ars_update(torch.zeros(2, 1, dtype=torch.float64), delta, rp, rm, top=1, step_size=1.0)
    assert new[0, 0] == 0.0 and new[1, 0] > 0.0


def test_registry_settings():
    base = dict(action_dim=2, feature_dim=3, batch_shape=(), init_variance=0.04)
    s = make_search("ars", rollouts=50, elites=25, **base)
    assert (s.directions, s.top) == (25, 12)
    assert math.isclose(s.noise, 0.2) and math.isclose(s.step_size, 0.05)  # nu = sqrt(s0), alpha = nu / 4
    assert make_search("ars", rollouts=50, elites=None, **base).top == 12  # N // 2
    assert make_search("ars", rollouts=20, elites=5, **base).top == 2  # the 5 of 20 elites' share
    assert make_search("ars", rollouts=4, elites=1, **base).top == 1
    assert make_search("ars", rollouts=4, elites=None, **base).top == 1
    assert (s.latent_dims, s.principal_direction) == (None, None)


def test_errors():
    mean0 = torch.zeros(2, 2)
    with pytest.raises(ValueError, match="ars pairs its rollouts: give an even number of rollouts H"):
        make_search("ars", action_dim=2, feature_dim=2, batch_shape=(), rollouts=7, elites=None, init_variance=1.0)
    with pytest.raises(ValueError, match="top b"):
        ARSSearch(mean0, init_variance=1.0, rollouts=6, top=4)
    with pytest.raises(ValueError, match="step size"):
        ARSSearch(mean0, init_variance=1.0, rollouts=6, step_size=0.0)
    search = ARSSearch(mean0, init_variance=1.0, rollouts=6)
    with pytest.raises(RuntimeError, match="without a matching ask"):
        search.tell(one_step_td(torch.zeros(6)))
    search.ask()
    with pytest.raises(ValueError, match="NaN or infinite"):
        search.tell(one_step_td(torch.tensor([0.0, 1.0, float("nan"), 0.0, 0.0, 0.0])))
