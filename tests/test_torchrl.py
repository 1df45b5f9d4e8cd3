"""The TorchRL pieces together: actor in torchrl's Collector, specs, exploration types, and
collected data equal to the vectorised episode path."""

import functools

import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torch_pepper import EpisodicActor, PePPERLoss, PePPERPolicy, PoWERPolicy
from torch_pepper.envs import ArmTrackingEnv, BukinEnv, episodic_exploration

torch.set_num_threads(1)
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
