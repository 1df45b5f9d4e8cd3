"""The library under bad input: every mistake a user can make ends in an error that names
what is wrong, and a failed ``em_step`` leaves the policy exactly as it was. Also the
numerical edges the updates must survive (rewards near float32's limits, a large s0)."""

import math

import pytest
import torch
from tensordict import TensorDict

from torch_pepper import PePPERLoss, PePPERPolicy, PoWERLoss, PoWERPolicy
from torch_pepper import functional as F
from torch_pepper.envs import ArmTrackingEnv

torch.set_num_threads(1)
KEYS = ["features", "action", ("next", "reward")]
POLICIES = ["pepper", "power-diagonal", "power-full", "power-joint"]


def make(name, dtype=torch.float64, d=4, p=3, B=(2,)):
    if name == "pepper":
        pol = PePPERPolicy(action_dim=d, feature_dim=p, latent_dim=2, init_variance=0.3, batch_shape=B,
                           generator=torch.Generator().manual_seed(0), dtype=dtype)
        return pol, PePPERLoss(pol, elites=5)
    pol = PoWERPolicy(action_dim=d, feature_dim=p, covariance=name.split("-")[1], init_variance=0.3,
                      batch_shape=B, dtype=dtype)
    return pol, PoWERLoss(pol, elites=5)


def batch(pol, H=10, T=4, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    B = pol.batch_shape
    theta = pol.sample_theta(H, g).detach()
    phi = (torch.rand(*B, H, T, pol.feature_dim, generator=g, dtype=torch.float64) + 0.1).to(dtype)
    return TensorDict(
        {"features": phi, "action": pol(phi, theta).detach(),
         ("next", "reward"): torch.rand(*B, H, T, 1, generator=g, dtype=torch.float64).to(dtype),
         ("exploration", "theta"): theta.unsqueeze(-3).expand(*B, H, T, *theta.shape[-2:]).clone()},
        batch_size=[*B, H, T],
    )


def snapshot(pol):
    return {k: v.detach().clone() for k, v in pol.state_dict().items()}


def assert_unchanged(pol, before):
    for k, v in pol.state_dict().items():
        assert torch.equal(v, before[k]), f"{k} changed by a failed em_step"


@pytest.fixture
def denormals_kept():
    """Subnormal floats as IEEE has them (the command line flushes them to zero for speed)."""
    flushing = (torch.tensor([1e-40]) * torch.tensor([1.0])).item() == 0
    torch.set_flush_denormal(False)
    yield
    torch.set_flush_denormal(flushing)


# --------------------------------------------------------------------- missing and broken keys


@pytest.mark.parametrize("name", POLICIES)
@pytest.mark.parametrize("key", KEYS)
def test_missing_key_is_a_key_error_naming_it(name, key):
    pol, loss = make(name)
    td = batch(pol)
    before = snapshot(pol)
    with pytest.raises(KeyError, match=repr(key).replace("(", r"\(").replace(")", r"\)")):
        loss.em_step(td.exclude(key))
    assert_unchanged(pol, before)
    loss.em_step(td)  # the same batch with the key is fine
    assert not torch.equal(pol.M, before["M"])


@pytest.mark.parametrize("name", POLICIES)
@pytest.mark.parametrize("key", ["features", "action", ("exploration", "theta")])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_or_inf_is_a_value_error_naming_the_key(name, key, bad):
    pol, loss = make(name)
    td = batch(pol)
    x = td.get(key).clone()
    x[0, 3] = bad  # one whole rollout of learner 0 (theta is held for the episode)
    td.set(key, x)
    before = snapshot(pol)
    with pytest.raises(ValueError, match=f"{key!r}.*NaN or infinite".replace("(", r"\(").replace(")", r"\)")):
        loss.em_step(td)
    assert_unchanged(pol, before)


def test_missing_theta_for_power_is_a_key_error():
    pol, loss = make("power-full")
    before = snapshot(pol)
    with pytest.raises(KeyError, match="exploration"):
        loss.em_step(batch(pol).exclude(("exploration", "theta")))
    assert_unchanged(pol, before)


def test_nan_after_an_episode_end_is_padding_not_an_error():
    pol, loss = make("pepper")
    td = batch(pol)
    done = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
    done[:, 2, 1] = True  # rollout 2 ends at step 1
    td.set(("next", "done"), done)
    padded = td.clone()
    padded["action"][:, 2, 2:] = math.nan
    other, other_loss = make("pepper")
    loss.em_step(td)
    other_loss.em_step(padded)
    assert torch.equal(pol.M, other.M) and torch.equal(pol.W, other.W)


# --------------------------------------------------------------------- constructor arguments


@pytest.mark.parametrize("Loss,pol", [(PePPERLoss, lambda: make("pepper")[0]), (PoWERLoss, lambda: make("power-full")[0])])
@pytest.mark.parametrize("kwargs,match", [
    ({"elites": 0}, "elites"), ({"elites": -3}, "elites"), ({"elites": 2.5}, "elites"),
    ({"temperature": 0.0}, "temperature"), ({"temperature": -1.0}, "temperature"),
    ({"temperature": math.nan}, "temperature"), ({"variance_floor": -1e-6}, "variance_floor"),
    ({"variance_floor": math.nan}, "variance_floor"), ({"variance_floor": math.inf}, "variance_floor"),
    ({"weighting": "reps", "epsilon": 0.0}, "epsilon"), ({"weighting": "best"}, "weighting"),
])
def test_loss_constructors_refuse_bad_settings(Loss, pol, kwargs, match):
    with pytest.raises(ValueError, match=match):
        Loss(pol(), **kwargs)


def test_too_many_elites_names_the_argument_not_a_flag():
    pol, _ = make("pepper")
    with pytest.raises(ValueError, match="more than the 10 rollouts") as info:
        PePPERLoss(pol, elites=11).em_step(batch(pol))
    assert "--" not in str(info.value) and "elites" in str(info.value)


# --------------------------------------------------------------------- rewards near float32's limits


@pytest.mark.parametrize("name", POLICIES)
def test_float32_rewards_near_overflow_give_the_unscaled_update_exactly(name):
    """4^63 * r (~1e38): the reward-to-go overflows float32 without the safe scale; with it
    the update is bit for bit the one of the rewards r (a power of four scales every step
    exactly, Cholesky's square roots included)."""
    results = []
    for scale in (1.0, 4.0**63):
        pol, loss = make(name, dtype=torch.float32)
        td = batch(pol, T=12, dtype=torch.float32)
        td["next", "reward"] = td["next", "reward"] * scale
        assert scale == 1.0 or not torch.isfinite(td["next", "reward"].sum(-2)).all()  # it would overflow
        loss.em_step(td)
        results.append(snapshot(pol))
    for k in results[0]:
        assert torch.isfinite(results[1][k]).all(), k
        assert torch.equal(results[0][k], results[1][k]), k


@pytest.mark.parametrize("name", POLICIES)
def test_float32_subnormal_rewards_give_the_float64_update(name, denormals_kept):
    """Rewards ~1e-40 (float32 subnormals): the weighted sums would underflow to a singular
    system; in the safe scale the update matches the float64 one to float32 accuracy."""
    pol64, loss64 = make(name)
    td64 = batch(pol64)
    td64["next", "reward"] = td64["next", "reward"] * 1e-40
    pol32, _ = make(name)
    pol32 = pol32.to(torch.float32)  # the same start, in float32
    loss32 = (PePPERLoss if name == "pepper" else PoWERLoss)(pol32, elites=5)
    td32 = td64.apply(lambda x: x.float() if x.is_floating_point() else x)
    r = td32["next", "reward"]
    assert (r[r > 0] < torch.finfo(torch.float32).tiny).all()  # subnormal in float32
    loss64.em_step(td64)
    loss32.em_step(td32)
    want = snapshot(pol64)
    for k, v in snapshot(pol32).items():
        assert torch.isfinite(v).all(), k
        assert torch.allclose(v.double(), want[k], rtol=1e-3, atol=1e-5), k


def test_reward_scale_is_an_exact_power_of_two_and_one_for_ordinary_rewards():
    torch.set_flush_denormal(False)  # 1e-40 is a float32 denormal: the command line flushes them in-process
    r = torch.tensor([[[1e38, 5.0]], [[1e-40, 0.0]], [[0.3, 2.0]], [[0.0, 0.0]]])  # (4 learners, 1, 2)
    f = F.reward_scale(r)
    mantissa, _ = torch.frexp(f)
    assert torch.equal(mantissa, torch.full_like(f, 0.5))  # 2^m
    top = (r * f * f).amax((-2, -1))
    assert (top[:2] >= 0.5).all() and (top[:2] < 2).all()
    assert f[2].item() == 1.0 and f[3].item() == 1.0


# --------------------------------------------------------------------- the covariance floor in float32


def test_floor_survives_float32_and_is_bit_exact_where_the_absolute_floor_dominates():
    g = torch.Generator().manual_seed(2)
    e = torch.randn(3, 1, 8, generator=g) * 100.0  # k = 3 rollouts, p = 8: rank 3, entries ~1e4
    R = torch.rand(3, generator=g) + 0.5
    S = torch.einsum("h,hia,hib->iab", R, e, e) / R.sum()
    eye = torch.eye(8)
    assert torch.linalg.cholesky_ex(S + 1e-6 * eye).info.item() != 0  # the added floor is lost
    floored = F.power_full_update(e, R, floor=1e-6)
    assert torch.linalg.cholesky_ex(floored).info.item() == 0
    assert (floored - S).abs().max() < 1e-3 * S.abs().max()  # a few ulps, no more
    small = S * 1e-6  # moderate variances: exactly S + floor I, as before
    assert torch.equal(F.floor_covariance(small, 1e-6), small + 1e-6 * eye)


@pytest.mark.parametrize("cov", ["full", "joint"])
def test_power_at_a_large_initial_variance_stays_sampleable_in_float32(cov):
    """The 26-joint arm at s0 = 1e4: power-full's covariance used to turn indefinite at ~6 iterations."""
    env = ArmTrackingEnv(num_joints=26, horizon=50, num_features=19, batch_size=(2, 50))
    pol = PoWERPolicy(action_dim=26, feature_dim=19, covariance=cov, init_variance=1e4, batch_shape=(2,))
    loss = PoWERLoss(pol, elites=25)
    g = torch.Generator().manual_seed(0)
    for _ in range(12):
        loss.em_step(env.episode(pol.sample_theta(50, g)))
        C = pol.Sigma if cov == "full" else pol.S
        assert torch.isfinite(C).all() and torch.linalg.cholesky_ex(C).info.eq(0).all()


# --------------------------------------------------------------------- rows that are not one episode each


@pytest.mark.parametrize("name", POLICIES)
def test_rows_not_starting_an_episode_or_holding_two_are_refused_unchanged(name):
    pol, loss = make(name)
    td = batch(pol)  # [2, 10, 4]
    is_init = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
    is_init[..., 0, :] = True
    td.set("is_init", is_init)
    before = snapshot(pol)
    late = td.clone()
    late["is_init"][1, 4, 0] = False  # one row begins in the middle of an episode
    with pytest.raises(ValueError, match="1 of 20 rows.*'is_init' is False at step 0"):
        loss.em_step(late)
    two = td.clone()
    two["next", "done"] = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
    two["next", "done"][0, 2, 1] = two["next", "done"][0, 2, 3] = True  # steps 0-1, then 2-3
    two["is_init"][0, 2, 2] = True
    with pytest.raises(ValueError, match="1 of 20 rows.*more than one complete episode.*split_episodes"):
        loss.em_step(two)
    assert_unchanged(pol, before)
    two["is_init"][0, 2, 2] = False  # a done at 3 inside a masked remainder, without a new start: one episode
    two["next", "done"][0, 2, 2] = True
    loss.em_step(two)
