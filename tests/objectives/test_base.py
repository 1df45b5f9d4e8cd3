"""What every EM loss shares (``objectives/base.py``): input checks (a failed ``em_step``
leaves the policy exactly as it was), masks and padding, rows that are not one episode,
dtypes, rewards near float32's limits, unreached features, the parameter-space update."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from tests.helpers import DT, collect, pepper, power, rollout_batch, small_policy
from torch_pepper import (
    EpisodicActor,
    GaussianTimeFeatures,
    PePPERLoss,
    PePPERPolicy,
    PoWERLoss,
    PoWERPolicy,
)
from torch_pepper import functional as F
from torch_pepper.envs import episodic_exploration
from torch_pepper.rollouts.episode_split import split_episodes
from torch_pepper.functional.pepper import (
    excited_features,
)
from torch_pepper.modules.policies import THETA_KEY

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


class PointMassEnv(EnvBase):
    """A 1-D point mass, ``x' = x + a`` from ``x = 0``, reward ``-|x' - 1|``; the episode
    terminates when ``|x'| > 2`` or at a step drawn per episode in ``[T/3, T]``. Batched;
    time features of the step index."""

    batch_locked = True

    def __init__(self, batch_size=(), horizon=30, num_features=10, seed=0):
        super().__init__(batch_size=torch.Size(batch_size))
        self.horizon = horizon
        self.features = GaussianTimeFeatures(num_features, variance=3.0, spacing=3.0)
        B = self.batch_size
        step = Bounded(low=1, high=horizon + 1, shape=(*B, 1), dtype=torch.int64)
        self.observation_spec = Composite(step=step, limit=step.clone(), x=Unbounded(shape=(*B, 1)),
                                          features=Unbounded(shape=(*B, num_features)), shape=B)
        self.action_spec = Unbounded(shape=(*B, 1))
        self.reward_spec = Unbounded(shape=(*B, 1))
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=B)
        self.set_seed(seed)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _phi(self, step):
        return self.features(step.clamp_max(self.horizon).squeeze(-1).float())

    def _reset(self, td, **kwargs):
        B, T = self.batch_size, self.horizon
        step = torch.ones(*B, 1, dtype=torch.int64)
        false = torch.zeros(*B, 1, dtype=torch.bool)
        return TensorDict({"step": step, "limit": torch.randint(T // 3, T + 1, (*B, 1), generator=self.rng),
                           "x": torch.zeros(*B, 1), "features": self._phi(step),
                           "done": false, "terminated": false.clone(), "truncated": false.clone()}, batch_size=B)

    def _step(self, td):
        x, step = td["x"] + td["action"], td["step"]
        terminated = (x.abs() > 2.0) | (step >= td["limit"])
        truncated = (step >= self.horizon) & ~terminated
        return TensorDict({"step": step + 1, "limit": td["limit"], "x": x, "features": self._phi(step + 1),
                           "reward": -(x - 1.0).abs(), "done": terminated | truncated,
                           "terminated": terminated, "truncated": truncated}, batch_size=self.batch_size)


L, H, T = 3, 16, 30


def point_mass_run(algorithm, iterations=20):
    """``iterations`` EM updates on collected, split batches; the mean policy's return before/after."""
    if algorithm == "pepper":
        pol = PePPERPolicy(action_dim=1, feature_dim=10, latent_dim=1, init_variance=0.05, batch_shape=(L,),
                           generator=torch.Generator().manual_seed(0))
        loss = PePPERLoss(pol, elites=8, weighting="reps")
    else:
        pol = PoWERPolicy(action_dim=1, feature_dim=10, covariance=algorithm, init_variance=0.05, batch_shape=(L,))
        loss = PoWERLoss(pol, elites=8, weighting="reps")
    env = episodic_exploration(PointMassEnv(batch_size=(L, H), horizon=T), pol)
    frames = L * H * T

    def mean_return():
        evaluation = episodic_exploration(PointMassEnv(batch_size=(L, H), horizon=T, seed=99), pol)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = evaluation.rollout(T, EpisodicActor(pol), break_when_any_done=False)
        r = td["next", "reward"].squeeze(-1)
        return (r * F.valid_mask(td["next", "done"].squeeze(-1))).sum(-1).mean().item()

    before = mean_return()
    collector = Collector(env, EpisodicActor(pol, seed=1), frames_per_batch=frames,
                          total_frames=frames * iterations, reset_at_each_iter=True)
    unreached = []
    for td in collector:
        batch = split_episodes(td)
        unreached.append(float((~excited_features(*_selected(loss, batch))).float().mean()))
        loss.em_step(batch)
        for name, x in pol.named_parameters():
            assert torch.isfinite(x).all(), name
    collector.shutdown()
    return before, mean_return(), sum(unreached) / len(unreached)


def _selected(loss, td):
    batch = loss.prepare(td)
    return batch.phi, batch.Q


@pytest.mark.parametrize("algorithm", ["pepper", "diagonal", "full"])
def test_an_env_with_early_ends_learns_with_unreached_time_features(algorithm):
    """The exact solve of (3.16) failed here ('input matrix is singular', then NaN) at the
    first batch where no selected rollout reached the last features."""
    check_env_specs(PointMassEnv(batch_size=(2, 3)))
    before, after, unreached = point_mass_run(algorithm)
    assert unreached > 0.05  # the case at hand: late features are often unexcited
    assert before < -15  # M = 0 stays at x = 0: -1 per step until the drawn end
    assert after > -10, (before, after)  # a mean update that does not learn stays at ~-21


def episode_batch(pol, B=(2,), Hn=10, Tn=6, seed=3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    theta = pol.sample_theta(Hn, g).detach()
    phi = (torch.rand(*B, Hn, Tn, pol.feature_dim, generator=g, dtype=torch.float64) + 0.1).to(dtype)
    return TensorDict({"features": phi, "action": pol(phi, theta).detach(),
                       ("next", "reward"): torch.rand(*B, Hn, Tn, 1, generator=g, dtype=torch.float64).to(dtype),
                       ("exploration", "theta"): theta.unsqueeze(-3).expand(*B, Hn, Tn, *theta.shape[-2:]).clone()},
                      batch_size=[*B, Hn, Tn])


@pytest.mark.parametrize("name", ["pepper", "diagonal", "full"])
def test_losses_keep_the_old_mean_and_exploration_of_an_unreached_feature(name):
    if name == "pepper":
        pol = PePPERPolicy(action_dim=3, feature_dim=4, latent_dim=2, init_variance=0.3, batch_shape=(2,),
                           generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        loss = PePPERLoss(pol, elites=5)
    else:
        pol = PoWERPolicy(action_dim=3, feature_dim=4, covariance=name, init_variance=0.3, batch_shape=(2,),
                          dtype=torch.float64)
        loss = PoWERLoss(pol, elites=6, variance_floor=0.0)
    with torch.no_grad():
        pol.M.normal_(generator=torch.Generator().manual_seed(4))
    td = episode_batch(pol)
    td["features"][..., 3] = 0.0  # the last feature is never reached
    td["action"] = pol(td["features"], td["exploration", "theta"][..., 0, :, :]).detach()
    before = {k: v.detach().clone() for k, v in pol.state_dict().items()}
    loss.em_step(td)
    assert torch.equal(pol.M[..., 3], before["M"][..., 3])
    assert not torch.allclose(pol.M[..., :3], before["M"][..., :3])
    if name == "diagonal":
        assert torch.equal(pol.var[..., 3], before["var"][..., 3])
        assert not torch.allclose(pol.var[..., :3], before["var"][..., :3])
    if name == "full":
        assert torch.equal(pol.Sigma[..., 3, 3], before["Sigma"][..., 3, 3])
        assert (pol.Sigma[..., 3, :3] == 0).all()
        assert torch.linalg.cholesky_ex(pol.Sigma).info.eq(0).all()
    for k, v in pol.state_dict().items():
        assert torch.isfinite(v.float()).all(), k
    if name != "pepper":  # loss_em is stationary at the update in what it changes
        params = [pol.M, pol.kind.value(pol)]
        grads = torch.autograd.grad(loss(td)["loss_em"], params)
        for p, g in zip(params, grads):
            assert g.abs().max() < 1e-8 * (1 + p.abs().max()), g.abs().max()


def test_rows_that_do_not_start_an_episode_are_refused():
    pol = small_policy()
    first, second = collect(pol, frames=2 * 3 * 5 // 5 * 3, batches=2)  # rows of 3 steps: 5-step episodes
    PePPERLoss(pol, elites=2).em_step(first)  # starts at is_init: fine (the episode is cut at 3)
    before = pol.M.detach().clone()
    with pytest.raises(ValueError, match="is_init.*reset_at_each_iter=True.*frames_per_batch"):
        PePPERLoss(pol, elites=2).em_step(second)
    assert torch.equal(pol.M, before)


def test_an_early_end_followed_by_an_incomplete_remainder_is_masked_not_refused():
    pol = small_policy(torch.float64)
    td = episode_batch(pol, Tn=6)
    done = torch.zeros(2, 10, 6, 1, dtype=torch.bool)
    done[:, 0, 2] = True  # rollout 0 ends at step 2; steps 3.. are the next episode's start
    is_init = torch.zeros_like(done)
    is_init[:, :, 0] = True
    is_init[:, 0, 3] = True
    td.set(("next", "done"), done)
    td.set("is_init", is_init)
    trimmed = td.clone()
    trimmed["action"][:, 0, 3:] = 1e6  # what follows the first episode plays no part
    a, b = small_policy(torch.float64), small_policy(torch.float64)
    PePPERLoss(a, elites=5).em_step(td)
    PePPERLoss(b, elites=5).em_step(trimmed)
    assert torch.equal(a.M, b.M)


def test_a_float64_policy_learns_from_a_float32_env_at_float64_precision():
    pol = small_policy(torch.float64)
    (td,) = collect(pol, frames=2 * 3 * 5)
    assert td["action"].dtype == torch.float32 and td["exploration", "theta"].dtype == torch.float64
    theta = td["exploration", "theta"]
    assert torch.allclose(td["action"].double(), (theta @ td["features"].double().unsqueeze(-1)).squeeze(-1), atol=1e-6)
    as64 = td.apply(lambda x: x.double() if x.is_floating_point() else x)
    other = small_policy(torch.float64)
    PePPERLoss(pol, elites=2).em_step(td)
    PePPERLoss(other, elites=2).em_step(as64)
    for (k, p), (_, q) in zip(pol.named_parameters(), other.named_parameters()):
        assert p.dtype == torch.float64 and torch.equal(p, q), k


def test_a_float32_policy_casts_float64_data_as_casting_it_first_would():
    pol, other = small_policy(), small_policy()
    (td,) = collect(pol, frames=2 * 3 * 5)
    as64 = td.apply(lambda x: x.double() if x.is_floating_point() else x)
    PePPERLoss(pol, elites=2).em_step(as64)
    PePPERLoss(other, elites=2).em_step(td)  # the float32 data as collected
    for (k, p), (_, q) in zip(pol.named_parameters(), other.named_parameters()):
        assert p.dtype == torch.float32 and torch.equal(p, q), k


def test_parameter_space_mean_is_the_weighted_mean_of_the_rollouts_theta():
    g = torch.Generator().manual_seed(0)
    H, T, d, p = 6, 7, 3, 4
    theta = torch.randn(H, d, p, generator=g, dtype=torch.float64)
    phi = torch.randn(H, T, p, generator=g, dtype=torch.float64)  # every rollout its own states
    td = TensorDict({"features": phi, "action": (theta.unsqueeze(1) @ phi.unsqueeze(-1)).squeeze(-1),
                     ("next", "reward"): -torch.rand(H, T, 1, generator=g, dtype=torch.float64),
                     THETA_KEY: theta.unsqueeze(1).expand(H, T, d, p)}, batch_size=[H, T])
    for make in (lambda: PePPERPolicy(action_dim=d, feature_dim=p, latent_dim=2, dtype=torch.float64),
                 lambda: PoWERPolicy(action_dim=d, feature_dim=p, covariance="diagonal", dtype=torch.float64)):
        loss_cls = PePPERLoss if isinstance(make(), PePPERPolicy) else PoWERLoss
        policy = make()
        loss = loss_cls(policy, weighting="reps", space="parameter")
        batch = loss.prepare(td)
        w, picked = batch.rollout_weight, batch.theta  # the 6 rollouts' REPS weights and Theta, ranked
        assert torch.equal(picked.sort(0).values, theta.sort(0).values)
        loss.em_step(td)
        expected = (w[:, None, None] * picked).sum(0) / w.sum()
        assert torch.allclose(policy.M, expected, atol=1e-10)
        # the action-space mean of the same batch is a matrix-weighted average: another point
        action = make()
        loss_cls(action, weighting="reps").em_step(td)
        assert (action.M - expected).abs().max() > 1e-3
    with pytest.raises(KeyError, match="exploration"):
        PePPERLoss(PePPERPolicy(action_dim=d, feature_dim=p, latent_dim=1, dtype=torch.float64), weighting="reps",
                   space="parameter").em_step(td.exclude(THETA_KEY))
