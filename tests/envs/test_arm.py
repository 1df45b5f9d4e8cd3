"""The planar arm env (``envs/arm.py``): specs, the vectorised episode against ``rollout``,
rewards, features, resets and seeding."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torch_pepper.envs.arm import ArmTrackingEnv, ellipse_target
from torch_pepper.envs.arm_kinematics import (
    planar_arm_urdf,
    planar_forward_kinematics,
)
from torch_pepper.modules.time_features import GaussianTimeFeatures

torch.set_num_threads(1)


def test_ellipse_target():
    tgt = ellipse_target(26, 50, dtype=torch.float64)
    assert tgt.shape == (50, 2)
    t = 1.0
    torch.testing.assert_close(
        tgt[0], torch.tensor([math.cos(0.15 * t) + 23.5, 1.5 * math.sin(0.15 * t) + 2.0], dtype=torch.float64)
    )
    t = 50.0
    torch.testing.assert_close(
        tgt[-1], torch.tensor([math.cos(0.15 * t) + 23.5, 1.5 * math.sin(0.15 * t) + 2.0], dtype=torch.float64)
    )


@pytest.mark.parametrize("kinematics", ["closed_form", "pytorch_kinematics"])
@pytest.mark.parametrize("batch_size", [(), (4,), (3, 5)])
def test_check_env_specs(batch_size, kinematics):
    env = ArmTrackingEnv(batch_size=batch_size, kinematics=kinematics, horizon=6, seed=0)
    check_env_specs(env)
    assert env.batch_size == torch.Size(batch_size)
    assert env.action_spec.shape == (*batch_size, 26)
    assert env.observation_spec["features"].shape == (*batch_size, 19)
    assert env.observation_spec["step"].dtype == torch.int64


def test_check_env_specs_float64():
    env = ArmTrackingEnv(batch_size=(2,), dtype=torch.float64, num_joints=4, num_features=3, horizon=5)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "reward"].dtype == td["features"].dtype == torch.float64


def _linear_policy(theta):
    """action = theta @ features; also records theta, as the library's policies do."""

    class Linear(torch.nn.Module):
        def forward(self, features):
            return (theta @ features.unsqueeze(-1)).squeeze(-1), theta

    return TensorDictModule(Linear(), in_keys=["features"], out_keys=["action", ("exploration", "theta")])


@pytest.mark.parametrize(
    "batch_size, kinematics, dtype",
    [
        ((3, 4), "closed_form", torch.float32),
        ((2,), "pytorch_kinematics", torch.float32),
        ((), "closed_form", torch.float64),
        ((2, 2), "pytorch_kinematics", torch.float64),
    ],
)
def test_episode_equals_rollout(batch_size, kinematics, dtype):
    env = ArmTrackingEnv(batch_size=batch_size, kinematics=kinematics, dtype=dtype, seed=1)
    g = torch.Generator().manual_seed(2)
    theta = 0.5 * torch.randn(*batch_size, 26, 19, generator=g, dtype=dtype)
    T = env.horizon
    rollout = env.rollout(T + 10, _linear_policy(theta))  # stops at the episode's end
    episode = env.episode(theta)
    assert rollout.batch_size == episode.batch_size == (*batch_size, T)
    assert rollout.names[-1] == episode.names[-1] == "time"
    assert set(rollout.keys(True, True)) == set(episode.keys(True, True))
    for key in rollout.keys(True, True):
        torch.testing.assert_close(episode[key], rollout[key], msg=lambda m, k=key: f"{k}: {m}")
    # the data is not trivially equal: rewards vary over time and over the batch
    assert episode["next", "reward"].std() > 1e-3


def test_episode_matches_hand_computation():
    env = ArmTrackingEnv(batch_size=(5,), dtype=torch.float64)
    theta = 0.3 * torch.randn(5, 26, 19, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    td = env.episode(theta)
    T = env.horizon
    phi = GaussianTimeFeatures(19, variance=3.0, spacing=3.0).double()(torch.arange(1, T + 1).double())
    action = torch.einsum("bnp,tp->btn", theta, phi)
    torch.testing.assert_close(td["action"], action)
    distance = (planar_forward_kinematics(action) - ellipse_target(26, T, dtype=torch.float64)).norm(dim=-1)
    torch.testing.assert_close(td["next", "distance"].squeeze(-1), distance)
    torch.testing.assert_close(td["next", "reward"], torch.exp(-td["next", "distance"]))
    torch.testing.assert_close(td[("exploration", "theta")], theta.unsqueeze(1).expand(5, T, 26, 19))


def test_reward_and_done():
    T = 7
    env = ArmTrackingEnv(batch_size=(2, 3), horizon=T, seed=0)
    theta = 0.2 * torch.randn(2, 3, 26, 19, generator=torch.Generator().manual_seed(4))
    td = env.rollout(3 * T, _linear_policy(theta))
    assert td.shape[-1] == T  # the rollout ends with the episode
    torch.testing.assert_close(td["next", "reward"], torch.exp(-td["next", "distance"]))
    assert (td["next", "reward"] > 0).all() and (td["next", "reward"] <= 1).all()
    done = td["next", "done"].squeeze(-1)
    assert done[..., -1].all() and not done[..., :-1].any()
    assert torch.equal(td["next", "terminated"], td["next", "done"])
    assert not td["done"].any()
    steps = torch.arange(1, T + 1)
    assert torch.equal(td["step"].squeeze(-1), steps.expand(2, 3, T))
    assert torch.equal(td["next", "step"].squeeze(-1), (steps + 1).expand(2, 3, T))
    # after reset: start configuration (all zeros, tip at (26, 0)) against the first target
    reset = env.reset()
    d0 = (torch.tensor([26.0, 0.0]) - ellipse_target(26, 1)[0]).norm()
    torch.testing.assert_close(reset["distance"], d0.expand(2, 3, 1))
    # zero action: the arm stretched along x, distance to each target by hand
    ep = env.episode(torch.zeros(26, 19))
    d = (torch.tensor([26.0, 0.0]) - ellipse_target(26, T)).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(ep["next", "distance"], d)
    assert ep["next", "done"].squeeze(-1).tolist() == [False] * (T - 1) + [True]


def test_features_in_observation_exactly():
    p, var, spacing, T = 7, 2.0, 5.0, 12
    env = ArmTrackingEnv(
        batch_size=(3,), num_joints=4, horizon=T, num_features=p, feature_variance=var, feature_spacing=spacing
    )
    features = GaussianTimeFeatures(p, variance=var, spacing=spacing)
    td = env.rollout(T, lambda td: td.set("action", torch.ones(3, 4)))
    for t in range(1, T + 1):
        expected = features(torch.tensor([float(t)]))[0]
        assert torch.equal(td["features"][:, t - 1], expected.expand(3, p)), t
        assert torch.equal(td["next", "features"][:, t - 1], features(torch.tensor([t + 1.0]))[0].expand(3, p))
    ep = env.episode(torch.zeros(3, 4, p))
    torch.testing.assert_close(ep["features"], td["features"], rtol=0, atol=1e-7)


def test_partial_reset_keeps_other_steps():
    env = ArmTrackingEnv(batch_size=(3,), num_joints=3, horizon=5)
    td = env.reset()
    for _ in range(2):
        td = env.step(td.set("action", torch.zeros(3, 3)))["next"]
    assert td["step"].squeeze(-1).tolist() == [3, 3, 3]
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    td = env.reset(td)
    assert td["step"].squeeze(-1).tolist() == [1, 3, 3]


def test_seeding():
    a = ArmTrackingEnv(seed=123)
    b = ArmTrackingEnv(seed=0)
    b.set_seed(123)
    assert a.rng.initial_seed() == b.rng.initial_seed() == 123
    assert torch.equal(torch.rand(4, generator=a.rng), torch.rand(4, generator=b.rng))
    torch.manual_seed(5)
    c = ArmTrackingEnv()
    torch.manual_seed(5)
    d = ArmTrackingEnv()
    assert c.rng.initial_seed() == d.rng.initial_seed()
    # the env itself is deterministic
    theta = torch.randn(26, 19)
    torch.testing.assert_close(a.episode(theta), b.episode(theta), rtol=0, atol=0)


def test_bad_arguments():
    with pytest.raises(ValueError):
        ArmTrackingEnv(kinematics="mujoco")
    with pytest.raises(ValueError):
        ArmTrackingEnv().episode(torch.zeros(26, 18))
    with pytest.raises(ValueError):
        planar_arm_urdf(0)
