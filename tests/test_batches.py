"""The batches a TorchRL user actually collects: episodes that end early (unexcited late time
features), rows that do not start an episode, rows of several episodes (split_episodes),
a float64 policy in a float32 env, MultiSyncCollector workers, signed rewards."""

import os
import pickle
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torch_pepper import (
    EpisodicActor,
    GaussianTimeFeatures,
    PePPERLoss,
    PePPERPolicy,
    PoWERLoss,
    PoWERPolicy,
)
from torch_pepper import functional as F
from torch_pepper.envs import ArmTrackingEnv, episodic_exploration
from torch_pepper.envs.episode_split import split_episodes
from torch_pepper.functional.pepper import (
    EXCITATION_THRESHOLD,
    excited_features,
    feature_excitation,
)

torch.set_num_threads(1)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# --------------------------------------------------------------------- a foreign env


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


# --------------------------------------------------------------------- the mean update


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


def rollout_batch(pol, B=(2,), Hn=10, Tn=6, seed=3, dtype=torch.float64):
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
    td = rollout_batch(pol)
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


# --------------------------------------------------------------------- rows and episodes


def small_arm(batch=(2, 3)):
    return ArmTrackingEnv(num_joints=3, horizon=5, num_features=3, batch_size=batch)


def small_policy(dtype=None):
    return PePPERPolicy(action_dim=3, feature_dim=3, latent_dim=2, init_variance=0.05, batch_shape=(2,),
                        generator=torch.Generator().manual_seed(0), dtype=dtype)


def collect(pol, frames, batches=1, dtype=None, **kwargs):
    env = episodic_exploration(small_arm(), pol)
    collector = Collector(env, EpisodicActor(pol, seed=1), frames_per_batch=frames, total_frames=frames * batches,
                          **kwargs)
    out = [td for td in collector]
    collector.shutdown()
    return out


def test_rows_that_do_not_start_an_episode_are_refused():
    pol = small_policy()
    first, second = collect(pol, frames=2 * 3 * 5 // 5 * 3, batches=2)  # rows of 3 steps: 5-step episodes
    PePPERLoss(pol, elites=2).em_step(first)  # starts at is_init: fine (the episode is cut at 3)
    before = pol.M.detach().clone()
    with pytest.raises(ValueError, match="is_init.*reset_at_each_iter=True.*frames_per_batch"):
        PePPERLoss(pol, elites=2).em_step(second)
    assert torch.equal(pol.M, before)


def test_concatenated_episodes_are_refused_and_split_episodes_makes_them_learnable():
    pol, other = small_policy(), small_policy()
    (td,) = collect(pol, frames=2 * 3 * 10)  # two whole 5-step episodes per row
    with pytest.raises(ValueError, match="more than one complete episode.*split_episodes"):
        PePPERLoss(pol, elites=2).em_step(td)
    split = split_episodes(td)
    assert split.batch_size == torch.Size([2, 6, 5]) and split["mask"].all()
    PePPERLoss(pol, elites=2).em_step(split)
    # the same update as the two halves side by side: the first episodes, then the second ones
    PePPERLoss(other, elites=2).em_step(torch.cat([td[..., :5], td[..., 5:]], dim=1))
    for (k, p), (_, q) in zip(pol.named_parameters(), other.named_parameters()):
        assert torch.equal(p, q), k


def test_an_early_end_followed_by_an_incomplete_remainder_is_masked_not_refused():
    pol = small_policy(torch.float64)
    td = rollout_batch(pol, Tn=6)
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


def test_split_episodes_keeps_whole_episodes_one_per_row():
    # learner 0: rows with episodes (2 done, 3 done, 1 cut) and (6, the row's only one);
    # learner 1: (1 done, 4 done, 1 done) and (2 done, 4 cut)
    init = torch.tensor([[[1, 0, 1, 0, 0, 1], [1, 0, 0, 0, 0, 0]],
                         [[1, 1, 0, 0, 0, 1], [1, 0, 1, 0, 0, 0]]], dtype=torch.bool)
    done = torch.tensor([[[0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0]],
                         [[1, 0, 0, 0, 1, 1], [0, 1, 0, 0, 0, 0]]], dtype=torch.bool)
    x = torch.arange(24.0).reshape(2, 2, 6)
    td = TensorDict({"is_init": init.unsqueeze(-1), ("next", "done"): done.unsqueeze(-1), "x": x}, [2, 2, 6])
    out = split_episodes(td)
    # H' = min(3, 4) complete episodes, by start step then row; T' = 6 (learner 0's row 1)
    assert out.batch_size == torch.Size([2, 3, 6])
    assert out["x"][0].tolist() == [[0, 1, 1, 1, 1, 1], [6, 7, 8, 9, 10, 11], [2, 3, 4, 4, 4, 4]]
    assert out["x"][1].tolist() == [[12, 12, 12, 12, 12, 12], [18, 19, 19, 19, 19, 19], [13, 14, 15, 16, 16, 16]]
    lengths = out["mask"].sum(-1)
    assert lengths.tolist() == [[2, 6, 3], [1, 2, 4]]
    last = torch.arange(6) == lengths.unsqueeze(-1) - 1
    ended = torch.tensor([[True, False, True], [True, True, True]])  # the row's only episode has no done
    assert torch.equal(out["next", "done"].squeeze(-1), ~out["mask"] | (last & ended.unsqueeze(-1)))
    assert out["is_init"].squeeze(-1)[..., 0].all() and not out["is_init"].squeeze(-1)[..., 1:].any()
    with pytest.raises(ValueError, match="is_init"):
        split_episodes(td[..., 1:])


# --------------------------------------------------------------------- dtype and device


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


# --------------------------------------------------------------------- worker processes


def test_actor_pickles_with_its_generator_state():
    pol = small_policy()
    actor = EpisodicActor(pol, generator=torch.Generator().manual_seed(5))
    copy = pickle.loads(pickle.dumps(actor))
    assert copy.seed == 5 and actor.seed == 5
    assert torch.equal(copy.generator.get_state(), actor.generator.get_state())
    assert torch.equal(pol.sample_theta(4, copy.generator), pol.sample_theta(4, actor.generator))


def draw(actor):
    td = TensorDict({"features": torch.rand(2, 3, 3, generator=torch.Generator().manual_seed(0)),
                     "is_init": torch.ones(2, 3, 1, dtype=torch.bool),
                     ("exploration", "theta"): torch.zeros(2, 3, 3, 3)}, [2, 3])
    return actor(td)["exploration", "theta"]


@pytest.fixture
def global_rng():
    """The tests below seed torch's global generator, as a worker process would: restore it."""
    with torch.random.fork_rng():
        yield


def test_each_process_draws_its_own_reproducible_stream(monkeypatch, global_rng):
    from torch_pepper.modules import actor as actor_module

    pol = small_policy()
    torch.manual_seed(123)
    home = draw(EpisodicActor(pol, generator=torch.Generator().manual_seed(1)))
    assert torch.equal(home, draw(EpisodicActor(pol, seed=1)))  # the builder: the given stream
    actor = EpisodicActor(pol, seed=1)
    monkeypatch.setattr(actor_module.os, "getpid", lambda: 10**6)  # "another process"
    streams = {}
    for worker_seed in (7, 8, 7):
        torch.manual_seed(worker_seed)  # what collector.set_seed / SeededEnvFactory do in a worker
        copy = pickle.loads(pickle.dumps(actor))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            streams.setdefault(worker_seed, []).append(draw(copy))
    assert torch.equal(streams[7][0], streams[7][1])  # reproducible
    assert not torch.allclose(streams[7][0], streams[8][0])  # the workers differ
    assert not torch.allclose(streams[7][0], home)
    torch.manual_seed(123)  # the builder's seed: an unseeded (forked) worker
    with pytest.warns(RuntimeWarning, match="not reproducible"):
        forked = draw(actor)
    monkeypatch.setattr(actor_module.os, "getpid", lambda: 10**6 + 1)
    with pytest.warns(RuntimeWarning):
        sibling = draw(actor)
    assert not torch.allclose(forked, sibling)  # the pid keeps them apart


MULTI_SYNC = textwrap.dedent("""
    import sys
    import torch
    from torchrl.collectors import MultiSyncCollector
    from torch_pepper import EpisodicActor, PePPERPolicy
    from torch_pepper.envs import ArmTrackingEnv, episodic_exploration

    def make_policy():
        return PePPERPolicy(action_dim=3, feature_dim=3, latent_dim=2, init_variance=0.05, batch_shape=(2,),
                            generator=torch.Generator().manual_seed(0))

    def make_env():
        return episodic_exploration(ArmTrackingEnv(num_joints=3, horizon=5, num_features=3, batch_size=(2, 4)),
                                    make_policy())

    if __name__ == "__main__":
        torch.set_num_threads(1)
        policy = make_policy()
        frames = 2 * 2 * 4 * 5
        collector = MultiSyncCollector([make_env] * 2, EpisodicActor(policy, seed=1), frames_per_batch=frames,
                                       total_frames=2 * frames, cat_results="stack")
        collector.set_seed(7)  # worker 0: torch.manual_seed(7)
        batches = []
        for i, td in enumerate(collector):
            batches.append(td["exploration", "theta"][..., 0, :, :].clone())  # (workers, 2, 4, 3, 3)
            if i == 0:  # the workers act with the weights the parent sends
                with torch.no_grad():
                    policy.M.fill_(100.0)
                collector.update_policy_weights_()
        collector.shutdown()
        torch.save(batches, sys.argv[1])
""")


def test_multi_sync_collector_workers_explore_differently_and_reproducibly(tmp_path, monkeypatch, global_rng):
    """Spawned workers used to die unpickling the actor's generator ('unable to resize file')."""
    from torch_pepper.modules import actor as actor_module

    script, out = tmp_path / "multi_sync.py", tmp_path / "theta.pt"
    script.write_text(MULTI_SYNC)
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    try:
        done = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True,
                              timeout=120, check=False, cwd=tmp_path, env=env)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"MultiSyncCollector hung: {e}")
    assert done.returncode == 0, done.stderr[-3000:]
    first, second = torch.load(out)
    gap = (first[0].unsqueeze(-3) - first[1].unsqueeze(-4)).abs().amax(dim=(-1, -2))
    assert gap.min() > 1e-4  # no rollout of one worker equals any rollout of the other's
    assert (second - 100.0).abs().max() < 5.0  # drawn around the mean the parent sent
    # reproducible: worker 0 drew the stream of (seed 1, its torch seed 7), as any process would
    pol = small_policy()
    actor = EpisodicActor(pol, seed=1)
    monkeypatch.setattr(actor_module.os, "getpid", lambda: 10**6)
    torch.manual_seed(7)
    assert torch.equal(first[0], pol.sample_theta(4, actor._process_generator()).detach())


# --------------------------------------------------------------------- signed rewards


def test_signed_rewards_with_top_k_name_both_remedies():
    pol = small_policy()
    (td,) = collect(pol, frames=2 * 3 * 5)
    td["next", "reward"] = td["next", "reward"] - 2.0
    with pytest.raises(ValueError, match="weighting='reps'.*temperature=") as info:
        PePPERLoss(pol, elites=2).em_step(td)
    assert "any sign and scale" in str(info.value) and "cost" in str(info.value)
    PePPERLoss(pol, elites=2, weighting="reps").em_step(td)
    PePPERLoss(pol, elites=2, temperature=1.0).em_step(td)
