"""``EpisodicActor`` (``modules/actor.py``) in torchrl: specs, collectors, exploration types,
parallel envs, pickling into worker processes and their streams."""

import functools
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
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from tests.helpers import small_policy
from torch_pepper import (
    EpisodicActor,
    PePPERLoss,
    PePPERPolicy,
    PoWERPolicy,
)
from torch_pepper.envs import ArmTrackingEnv, BukinEnv, episodic_exploration

torch.set_num_threads(1)


REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout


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


T = 5


def make_arm(batch=(2, 4)):
    return ArmTrackingEnv(num_joints=3, horizon=T, num_features=3, batch_size=batch)


def make_policy(batch=(2,)):
    return PePPERPolicy(action_dim=3, feature_dim=3, latent_dim=2, init_variance=0.05, batch_shape=batch,
                        generator=torch.Generator().manual_seed(0))


def collect(env, policy, episodes=2, seed=1, exploration=ExplorationType.RANDOM):
    actor = EpisodicActor(policy, generator=torch.Generator().manual_seed(seed))
    frames = env.batch_size.numel() * T * episodes
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames, exploration_type=exploration)
    batch = next(iter(collector))
    collector.shutdown()
    return batch


def test_wrapped_envs_pass_check_env_specs():
    pol = make_policy()
    check_env_specs(episodic_exploration(make_arm(), pol))
    check_env_specs(episodic_exploration(BukinEnv(batch_size=(2, 3)), PePPERPolicy(action_dim=2, feature_dim=1, latent_dim=1, batch_shape=(2,))))


def test_collector_holds_exploration_per_episode():
    pol = make_policy()
    td = collect(episodic_exploration(make_arm(), pol), pol)
    assert td.batch_size == torch.Size([2, 4, 2 * T])
    theta = td["exploration", "theta"]  # (2, 4, 10, 3, 3)
    first, second = theta[..., :T, :, :], theta[..., T:, :, :]
    # constant within an episode ...
    assert torch.equal(first, first[..., :1, :, :].expand_as(first))
    assert torch.equal(second, second[..., :1, :, :].expand_as(second))
    # ... fresh for the next one, and different across rollouts
    assert (first[..., 0, :, :] - second[..., 0, :, :]).abs().amin(dim=(-1, -2)).min() > 0
    assert (first[:, 0, 0] - first[:, 1, 0]).abs().max() > 1e-3
    action = (theta @ td["features"].unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(td["action"], action, atol=1e-6)


def test_deterministic_exploration_acts_with_the_mean():
    pol = make_policy()
    with torch.no_grad():
        pol.M.normal_(generator=torch.Generator().manual_seed(3))
    env = episodic_exploration(make_arm(), pol)
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.MEAN):
        td = collect(env, pol, episodes=1, exploration=mode)
        mean_action = pol(td["features"]).detach()
        assert torch.allclose(td["action"], mean_action, atol=1e-6)
    with set_exploration_type(ExplorationType.RANDOM):
        td = collect(env, pol, episodes=1)
        assert not torch.allclose(td["action"], pol(td["features"]).detach(), atol=1e-3)


def test_collector_data_equals_vectorised_episode_and_update():
    pol = make_policy()
    arm = make_arm()
    td = collect(episodic_exploration(arm, pol), pol, episodes=1)
    theta = td["exploration", "theta"][..., 0, :, :]  # (2, 4, 3, 3)
    fast = arm.episode(theta)
    for key in ["features", "action", ("next", "reward"), ("next", "distance")]:
        assert torch.allclose(td[key], fast[key], atol=1e-5), key
    assert torch.equal(td["next", "done"], fast["next", "done"])
    a, b = make_policy(), make_policy()
    PePPERLoss(a, elites=2).em_step(td)
    PePPERLoss(b, elites=2).em_step(fast)
    for (k, p), (_, q) in zip(a.named_parameters(), b.named_parameters()):
        assert torch.allclose(p, q, atol=1e-4), k


def test_actor_under_parallel_env():
    pol = PoWERPolicy(action_dim=3, feature_dim=3, covariance="full", init_variance=0.05, batch_shape=(2,))
    env = episodic_exploration(ParallelEnv(2, functools.partial(make_arm, batch=(3,)), mp_start_method="fork"), pol)
    try:
        td = collect(env, pol, episodes=2)
    finally:
        env.close(raise_if_closed=False)
    theta = td["exploration", "theta"]
    assert td.batch_size == torch.Size([2, 3, 2 * T])
    assert torch.equal(theta[..., :T, :, :], theta[..., :1, :, :].expand_as(theta[..., :T, :, :]))
    assert not torch.allclose(theta[..., 0, :, :], theta[..., T, :, :])
