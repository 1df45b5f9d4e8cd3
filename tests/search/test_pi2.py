"""PI^2-CMA: its functions against a plain loop over rollouts and steps and a hand-computed
case, the search's update against the same loop, learning a per-step tracking task, and the
errors it raises. (Learning a quadratic and exact resume: tests/test_peers.py.)"""

import math

import pytest
import torch
from tensordict import TensorDict

from torch_pepper.modules.time_features import GaussianTimeFeatures
from torch_pepper.functional import (
    pi2_averaged_probabilities,
    pi2_costs,
    pi2_covariance,
    pi2_probabilities,
    pi2_step_updates,
    pi2_time_average,
    pi2_time_weights,
    pibb_weights,
    valid_mask,
)
from torch_pepper.search import REGISTRY, PI2Search, make_search

torch.set_num_threads(1)
F64 = torch.float64


# -- a plain loop over learners, rollouts and steps: the papers' formulas one number at a time

def loop_update(eps, phi, r, mask, credit, h=10.0, floor=1e-9, covariance="first"):
    """``(dM, Sigma, P)`` of one PI^2-CMA update written out term by term."""
    B, H, T, p = phi.shape
    d = eps.shape[-2]
    S = torch.zeros(B, H, T, dtype=F64)
    for b in range(B):
        for k in range(H):
            for t in range(T):
                if not mask[b, k, t]:
                    continue
                if credit == "episode":  # cost-to-go over the valid steps
                    S[b, k, t] = -sum(r[b, k, s] for s in range(t, T) if mask[b, k, s])
                elif credit == "step":  # the step's own cost
                    S[b, k, t] = -r[b, k, t]
                else:  # -sum_s cos(phi_s, phi_t) r_s
                    c = 0.0
                    for s in range(T):
                        n_s, n_t = phi[b, k, s].norm(), phi[b, k, t].norm()
                        if mask[b, k, s] and n_s > 0 and n_t > 0:
                            c += (phi[b, k, s] @ phi[b, k, t]) / (n_s * n_t) * r[b, k, s]
                    S[b, k, t] = -c
    P = torch.zeros(B, H, T, dtype=F64)
    for b in range(B):
        for t in range(T):
            ks = [k for k in range(H) if mask[b, k, t]]
            if not ks:
                continue
            lo, hi = min(S[b, k, t] for k in ks), max(S[b, k, t] for k in ks)
            raw = {k: math.exp(-h * (S[b, k, t] - lo) / (hi - lo)) if hi > lo else 1.0 for k in ks}
            for k in ks:
                P[b, k, t] = raw[k] / sum(raw.values())
    dM = torch.zeros(B, d, p, dtype=F64)
    Sigma = torch.zeros(B, d, p, p, dtype=F64)
    for b in range(B):
        steps = []
        for t in range(T):
            dt = torch.zeros(d, p, dtype=F64)
            for k in range(H):
                n2 = phi[b, k, t] @ phi[b, k, t]
                if mask[b, k, t] and n2 > 0:
                    Mtk = torch.outer(phi[b, k, t], phi[b, k, t]) / n2  # R = I
                    dt += P[b, k, t] * eps[b, k] @ Mtk
            steps.append(dt)
        step_weight = [0.0] * T  # the time weights summed over the columns
        for j in range(p):
            w = []
            for t in range(T):
                ks = [k for k in range(H) if mask[b, k, t]]
                act = sum(phi[b, k, t, j].abs() for k in ks) / len(ks) if ks else 0.0
                w.append((T - t) * act if credit == "episode" else act)
                step_weight[t] += w[t]
            if sum(w) > 0:
                dM[b, :, j] = sum(w[t] * steps[t][:, j] for t in range(T)) / sum(w)
        if covariance == "first":
            Pk = [P[b, k, 0] for k in range(H)]
        else:  # the paper's temporal average of the per-step covariances
            Pk = [sum(step_weight[t] * P[b, k, t] for t in range(T)) / sum(step_weight) for k in range(H)]
        for i in range(d):
            Sigma[b, i] = sum(Pk[k] * torch.outer(eps[b, k, i], eps[b, k, i]) for k in range(H))
            Sigma[b, i] += floor * torch.eye(p, dtype=F64)
    return dM, Sigma, P


def random_case(seed=0, B=2, H=5, T=6, d=2, p=3):
    g = torch.Generator().manual_seed(seed)
    eps = torch.randn(B, H, d, p, generator=g, dtype=F64)
    phi = torch.randn(B, H, T, p, generator=g, dtype=F64)  # observation-like: signed, per rollout
    phi[0, 1, 2] = 0.0  # a valid step with no features
    r = torch.randn(B, H, T, generator=g, dtype=F64)
    done = torch.zeros(B, H, T, dtype=torch.bool)
    done[0, 0, 2] = done[1, 3, 0] = True  # episodes that end early
    done[1, :, T - 2] = True  # learner 1: no rollout reaches the last step
    return eps, phi, r, done


def functional_update(eps, phi, r, mask, credit, floor=1e-9, covariance="first"):
    phi = torch.where(mask.unsqueeze(-1), phi, torch.zeros_like(phi))
    P = pi2_probabilities(pi2_costs(r, phi, mask, credit), mask, 10.0)
    w = pi2_time_weights(phi, mask, credit)
    dM = pi2_time_average(pi2_step_updates(eps, phi, P), w)
    Pk = P[..., 0] if covariance == "first" else pi2_averaged_probabilities(P, w)
    return dM, pi2_covariance(eps, Pk, floor), P


@pytest.mark.parametrize("covariance", ["first", "average"])
@pytest.mark.parametrize("credit", ["episode", "features", "step"])
def test_functions_equal_a_plain_loop(credit, covariance):
    eps, phi, r, done = random_case()
    mask = valid_mask(done)
    dM, Sigma, P = functional_update(eps, phi, r, mask, credit, covariance=covariance)
    dM_ref, Sigma_ref, P_ref = loop_update(eps, phi, r, mask, credit, covariance=covariance)
    assert torch.allclose(P, P_ref, atol=1e-12)
    assert torch.allclose(dM, dM_ref, atol=1e-12)
    assert torch.allclose(Sigma, Sigma_ref, atol=1e-12)
    assert torch.equal(P[1, 3, 1:], torch.zeros(5, dtype=F64))  # after its end a rollout has no weight
    assert torch.equal(P[1, :, 5], torch.zeros(5, dtype=F64))  # a step no rollout reached
    reached = torch.ones(2, 6, dtype=F64)
    reached[1, 5] = 0.0
    assert torch.allclose(P.sum(-2), reached)  # 1 at every step some rollout reached


@pytest.mark.parametrize("covariance", ["first", "average"])
@pytest.mark.parametrize("credit", ["episode", "features", "step"])
def test_search_tell_is_the_loop_update(credit, covariance):
    eps, phi, r, done = random_case(seed=1)
    B, H, T, p = phi.shape
    d = eps.shape[-2]
    g = torch.Generator().manual_seed(5)
    mean0 = torch.randn(B, d, p, generator=g, dtype=F64)
    search = PI2Search(mean0, init_variance=0.3, rollouts=H, credit=credit, covariance=covariance,
                       variance_floor=1e-9, seed=2)
    theta = search.ask()
    eps = search._pending  # the exploration it drew, theta - mean0 up to rounding
    assert torch.allclose(theta - mean0.unsqueeze(-3), eps, atol=1e-12)
    r_nan = torch.where(valid_mask(done), r, torch.full_like(r, float("nan")))  # masked steps are never read
    phi_nan = torch.where(valid_mask(done).unsqueeze(-1), phi, torch.full_like(phi, float("nan")))
    td = TensorDict({"features": phi_nan, ("next", "reward"): r_nan[..., None], ("next", "done"): done[..., None]},
                    batch_size=[B, H, T])
    search.tell(td)
    dM, Sigma, _ = loop_update(eps, phi, r, valid_mask(done), credit, covariance=covariance)
    assert torch.allclose(search.mean, mean0 + dM, atol=1e-12)
    assert torch.allclose(search.cov, Sigma, atol=1e-12)


def test_a_tiny_case_by_hand():
    # H = 2 rollouts, T = 2 steps, d = 1, p = 2; both rollouts see phi_0 = (1, 1), phi_1 = (0, 2)
    eps = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]], dtype=F64)  # E_1 = (1, 0), E_2 = (0, 1)
    phi = torch.tensor([[[1.0, 1.0], [0.0, 2.0]]] * 2, dtype=F64)  # (H, T, p)
    r = torch.tensor([[-1.0, 0.0], [0.0, -2.0]], dtype=F64)
    mask = torch.ones(2, 2, dtype=torch.bool)
    S = pi2_costs(r, phi, mask, "episode")
    assert torch.equal(S, torch.tensor([[1.0, 0.0], [2.0, 2.0]], dtype=F64))  # cost-to-go
    P = pi2_probabilities(S, mask)
    a, b = 1 / (1 + math.exp(-10)), math.exp(-10) / (1 + math.exp(-10))  # both steps: s = (0, 1)
    assert torch.allclose(P, torch.tensor([[a, a], [b, b]], dtype=F64), rtol=1e-12)
    steps = pi2_step_updates(eps, phi, P)
    # t = 0: M = 11^T / 2, E_k M = (.5, .5) for both; t = 1: M = e_2 e_2^T, E_1 M = 0, E_2 M = (0, 1)
    assert torch.allclose(steps, torch.tensor([[[0.5, 0.5]], [[0.0, b]]], dtype=F64), rtol=1e-12)
    w = pi2_time_weights(phi, mask, "episode")
    assert torch.equal(w, torch.tensor([[2.0, 2.0], [0.0, 2.0]], dtype=F64))  # (T - t) |phi_tj|
    assert torch.equal(pi2_time_weights(phi, mask, "features"), torch.tensor([[1.0, 1.0], [0.0, 2.0]], dtype=F64))
    dM = pi2_time_average(steps, w)  # column 0: step 0 only; column 1: (2 * .5 + 2 b) / 4
    assert torch.allclose(dM, torch.tensor([[0.5, 0.25 + 0.5 * b]], dtype=F64), rtol=1e-12)
    Sigma = pi2_covariance(eps, P[..., 0], 0.01)
    assert torch.allclose(Sigma, torch.tensor([[[a + 0.01, 0.0], [0.0, b + 0.01]]], dtype=F64), rtol=1e-12)


def test_equal_costs_give_the_plain_average_of_the_projected_exploration():
    g = torch.Generator().manual_seed(3)
    H, d, p = 6, 3, 4
    eps = torch.randn(H, d, p, generator=g, dtype=F64)
    phi = torch.randn(H, 1, p, generator=g, dtype=F64)  # one step, features differing between rollouts
    mask = torch.ones(H, 1, dtype=torch.bool)
    P = pi2_probabilities(pi2_costs(torch.full((H, 1), 2.0, dtype=F64), phi, mask), mask)
    assert torch.equal(P, torch.full((H, 1), 1 / H, dtype=F64))
    dM = pi2_time_average(pi2_step_updates(eps, phi, P), pi2_time_weights(phi, mask))
    u = phi[:, 0] / phi[:, 0].norm(dim=-1, keepdim=True)
    plain = sum(eps[k] @ torch.outer(u[k], u[k]) for k in range(H)) / H
    assert torch.allclose(dM, plain, atol=1e-12)
    Sigma = pi2_covariance(eps, P[:, 0], 1e-9)
    plain_cov = torch.einsum("hdp,hdq->dpq", eps, eps) / H + 1e-9 * torch.eye(p, dtype=F64)
    assert torch.allclose(Sigma, plain_cov, atol=1e-12)


def test_probabilities_are_pibbs_per_step_without_a_mask():
    S = torch.randn(3, 7, 4, generator=torch.Generator().manual_seed(4), dtype=F64)
    P = pi2_probabilities(S, torch.ones_like(S, dtype=torch.bool))
    assert torch.allclose(P, pibb_weights(-S.transpose(-1, -2)).transpose(-1, -2), atol=1e-14)


def test_the_covariance_uses_the_first_steps_probabilities_and_its_floor():
    g = torch.Generator().manual_seed(6)
    H, T, d, p = 4, 3, 2, 3
    eps = torch.randn(H, d, p, generator=g, dtype=F64)
    P = torch.softmax(torch.randn(H, T, generator=g, dtype=F64), dim=0)  # differs per step
    Sigma = pi2_covariance(eps, P[:, 0], 0.5)
    for i in range(d):
        ref = sum(P[k, 0] * torch.outer(eps[k, i], eps[k, i]) for k in range(H)) + 0.5 * torch.eye(p, dtype=F64)
        assert torch.allclose(Sigma[i], ref, atol=1e-12)
        assert torch.linalg.eigvalsh(Sigma[i]).min() >= 0.5 - 1e-12
    assert torch.equal(Sigma, Sigma.transpose(-1, -2))


def tracking_td(theta, phi, target):
    """``T`` steps, reward ``r_t = -|Theta phi_t - target_t|^2``: ``[*B, H, T]``."""
    a = torch.einsum("...dp,tp->...td", theta, phi)
    r = -((a - target) ** 2).sum(-1)
    return TensorDict({"features": phi.expand(*r.shape, phi.shape[-1]), ("next", "reward"): r[..., None]},
                      batch_size=r.shape)


def test_pi2_learns_a_per_step_tracking_task():
    T, p, d = 20, 7, 2
    phi = GaussianTimeFeatures(p, variance=3.0, spacing=3.0)(torch.arange(1, T + 1, dtype=F64))  # (T, p)
    t = torch.arange(T, dtype=F64)
    target = torch.stack([torch.sin(2 * math.pi * t / T), 0.5 * torch.cos(2 * math.pi * t / T)], -1)  # (T, d)

    def error(M):  # mean squared tracking error over the steps: (*B,)
        return ((torch.einsum("...dp,tp->...td", M, phi) - target) ** 2).sum(-1).mean(-1)

    start = error(torch.zeros(d, p, dtype=F64))  # 0.625, the error of no update
    best = error(torch.linalg.lstsq(phi, target).solution.T)  # 0.0018, the features' limit
    final = {}
    for algo in ("pi2", "pibb"):
        s = make_search(algo, action_dim=d, feature_dim=p, batch_shape=(4,), rollouts=10, elites=None,
                        init_variance=1.0, seed=1, dtype=F64, **({"credit": "features"} if algo == "pi2" else {}))
        for _ in range(40):
            s.tell(tracking_td(s.ask(), phi, target))
        final[algo] = error(s.mean)
    assert float(best) < 0.005
    assert (final["pi2"] < 0.03 * start).all(), final  # measured: at most 0.011 of 0.625
    # per-step credit beats weighting whole episodes with the same budget (PI^BB, measured >= 0.06)
    assert final["pi2"].max() < final["pibb"].min(), final


def test_registry_entry_and_settings():
    assert REGISTRY["pi2"].credit
    s = make_search("pi2", action_dim=3, feature_dim=2, batch_shape=(2, 5), rollouts=4, elites=2, init_variance=0.7,
                    credit="features")
    assert isinstance(s, PI2Search) and s.credit == "step"  # the per-step cost on such tasks
    assert s.covariance == "average" and REGISTRY["pi2"].credit_for("features") == "step"
    episodic = make_search("pi2", action_dim=1, feature_dim=1, batch_shape=(1,), rollouts=2, elites=None,
                           init_variance=1.0)
    assert episodic.credit == "episode" and episodic.covariance == "first"
    theta = s.ask()
    assert theta.shape == (2, 5, 4, 3, 2) and theta.dtype == torch.float32
    assert torch.equal(s.cov, 0.7 * torch.eye(2).expand(2, 5, 3, 2, 2))
    assert s.latent_dims is None and s.principal_direction is None


def test_errors():
    s = make_search("pi2", action_dim=1, feature_dim=2, batch_shape=(3,), rollouts=4, elites=None, init_variance=1.0)
    good = TensorDict({"features": torch.ones(3, 4, 5, 2), ("next", "reward"): torch.zeros(3, 4, 5, 1)},
                      batch_size=[3, 4, 5])
    with pytest.raises(RuntimeError, match="without a matching ask"):
        s.tell(good)
    s.ask()
    with pytest.raises(ValueError, match="needs each step's features"):
        s.tell(TensorDict({("next", "reward"): torch.zeros(3, 4, 5, 1)}, batch_size=[3, 4, 5]))
    bad = good.clone()
    bad["next", "reward"][1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        s.tell(bad)
    with pytest.raises(ValueError, match="features have shape"):
        s.tell(TensorDict({"features": torch.ones(3, 4, 5, 3), ("next", "reward"): torch.zeros(3, 4, 5, 1)},
                          batch_size=[3, 4, 5]))
    with pytest.raises(ValueError, match="expects"):
        s.tell(good[:, :2])
    s.tell(good)  # still asked: the failed tells changed nothing
    with pytest.raises(ValueError, match="credit"):
        make_search("pi2", action_dim=1, feature_dim=1, batch_shape=(1,), rollouts=2, elites=None, init_variance=1.0,
                    credit="steps")
    with pytest.raises(ValueError, match="credit"):
        pi2_costs(torch.zeros(1, 1), torch.ones(1, 1, 1), torch.ones(1, 1, dtype=torch.bool), "steps")
