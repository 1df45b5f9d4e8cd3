"""The peers a robot-learning user would pick instead: PI^BB (its weights and update against a
hand-computed case and a plain loop, learning, exact resume) and separable CMA-ES (pycma's
diagonal mode, run as CMA-ES is), and ``--algos all|peers``."""

import math

import pytest
import torch
from tensordict import TensorDict

from torch_pepper.cli.parser import _check_algos
from torch_pepper.functional import pibb_update, pibb_weights
from torch_pepper.names import ALGORITHMS, PEERS
from torch_pepper.search import make_search

torch.set_num_threads(1)


def test_pibb_weights_match_the_papers_formula_by_hand():
    w = pibb_weights(torch.tensor([0.0, 1.0, 3.0], dtype=torch.float64), eliteness=10.0)
    # costs J = (0, -1, -3): s = (J - min) / (max - min) = (1, 2/3, 0); P ~ exp(-10 s)
    raw = torch.tensor([math.exp(-10.0), math.exp(-20.0 / 3.0), 1.0], dtype=torch.float64)
    assert torch.allclose(w, raw / raw.sum(), rtol=1e-12)
    assert torch.equal(pibb_weights(torch.zeros(2, 4)), torch.full((2, 4), 0.25))  # equal costs


def test_pibb_update_equals_a_plain_loop():
    g = torch.Generator().manual_seed(0)
    B, H, d, p = 2, 5, 3, 4
    theta = torch.randn(B, H, d, p, generator=g, dtype=torch.float64)
    mean = torch.randn(B, d, p, generator=g, dtype=torch.float64)
    w = pibb_weights(torch.randn(B, H, generator=g, dtype=torch.float64))
    new_mean, var = pibb_update(theta, w, mean, floor=1e-9)
    for b in range(B):
        m = sum(w[b, k] * theta[b, k] for k in range(H))
        v = sum(w[b, k] * (theta[b, k] - mean[b]) ** 2 for k in range(H))
        assert torch.allclose(new_mean[b], m, atol=1e-12) and torch.allclose(var[b], v.clamp_min(1e-9), atol=1e-12)


def quadratic_td(theta, target):
    """Episodes of ``T = p`` steps with return -|theta - target|^2: ``[*B, H, p]``. Step ``t``'s
    features are the unit vector ``e_t``, so its action is column ``t`` of theta, and its reward
    ``-|theta[:, t] - target[:, t]|^2`` (the searches that read only the returns see the
    quadratic; PI^2, which credits every step through its features, sees the same task)."""
    r = -((theta - target) ** 2).sum(-2)  # (*B, H, p): one step per column
    p = theta.shape[-1]
    phi = torch.eye(p, dtype=theta.dtype).expand(*r.shape, p)  # (*B, H, T = p, p)
    return TensorDict({("next", "reward"): r[..., None], "features": phi}, batch_size=[*r.shape])


def run(search, iterations, target):
    for _ in range(iterations):
        search.tell(quadratic_td(search.ask(), target))
    return search


@pytest.mark.parametrize("name", PEERS)
def test_peers_learn_a_quadratic_and_resume_exactly(name):
    settings = dict(action_dim=3, feature_dim=2, batch_shape=(4,), rollouts=12, elites=6, init_variance=1.0, seed=3,
                    dtype=torch.float64)
    target = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=torch.float64)
    start = ((make_search(name, **settings).mean - target) ** 2).sum((-1, -2))
    full = run(make_search(name, **settings), 30, target)
    err = ((full.mean - target) ** 2).sum((-1, -2))
    assert (err < 0.05 * start).all(), (name, err, start)  # |target|^2 = 15.25 at the start; no update: 15.25
    state = run(make_search(name, **settings), 15, target).state_dict()  # a checkpoint, then a fresh process:
    resumed = make_search(name, **settings)  # (pycma seeds numpy's global generator here)
    resumed.load_state_dict(state)
    assert torch.equal(run(resumed, 15, target).mean, full.mean)


def test_sep_cmaes_is_pycmas_diagonal_mode_and_cmaes_is_not():
    settings = dict(action_dim=3, feature_dim=2, batch_shape=(2,), rollouts=8, elites=4, init_variance=0.5)
    sep, full = make_search("sep-cmaes", **settings), make_search("cmaes", **settings)
    assert all(es.sm.covariance_matrix is None for es in sep.es)  # no full covariance is kept
    assert all(es.sm.covariance_matrix is not None for es in full.es)
    assert all(es.opts["CMA_mu"] == 4 and es.popsize == 8 for es in sep.es)
    point = make_search("sep-cmaes", **dict(settings, feature_dim=1))
    assert point.principal_direction.shape == (2, 3)


def test_algos_all_and_peers():
    assert _check_algos("all") == list(ALGORITHMS)
    assert _check_algos("peers") == list(PEERS)
    assert _check_algos("pepper,pibb") == ["pepper", "pibb"]
