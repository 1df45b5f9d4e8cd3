"""The planar arm: URDF, kinematics (pytorch-kinematics vs closed form vs by hand), the env,
its figures."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torch_pepper.envs.arm import ArmTrackingEnv, ellipse_target
from torch_pepper.envs.arm_kinematics import (
    arm_chain,
    chain_forward_kinematics,
    planar_arm_urdf,
    planar_forward_kinematics,
    planar_joint_positions,
)
from torch_pepper.modules.time_features import GaussianTimeFeatures
from torch_pepper.plotting import draw_arm, plot_arm

torch.set_num_threads(1)

PI = math.pi


# ----------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("shape", [(26,), (7, 26), (2, 3, 26), (5, 4)])
def test_pytorch_kinematics_equals_closed_form(shape):
    g = torch.Generator().manual_seed(sum(shape))
    q = (torch.rand(shape, generator=g, dtype=torch.float64) * 2 - 1) * 2 * PI
    chain = arm_chain(shape[-1], torch.float64, "cpu")
    pk_xy = chain_forward_kinematics(q, chain)
    cf_xy = planar_forward_kinematics(q)
    assert pk_xy.shape == cf_xy.shape == (*shape[:-1], 2)
    torch.testing.assert_close(pk_xy, cf_xy, rtol=0, atol=1e-10)
    # the closed form's tip is the last of its joint positions
    torch.testing.assert_close(planar_joint_positions(q)[..., -1, :], cf_xy, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "q, expected",
    [
        ((PI / 2, 0.0), (0.0, 2.0)),
        ((0.0, 0.0, 0.0), (3.0, 0.0)),
        ((0.0, PI / 2), (1.0, 1.0)),
        ((PI,), (-1.0, 0.0)),
        ((PI / 2, -PI / 2, PI / 2), (1.0, 2.0)),
        ((PI / 3, PI / 3), (0.5 - 0.5, math.sqrt(3) / 2 + math.sqrt(3) / 2)),
    ],
)
def test_small_arms_by_hand(q, expected):
    q = torch.tensor(q, dtype=torch.float64)
    expected = torch.tensor(expected, dtype=torch.float64)
    torch.testing.assert_close(planar_forward_kinematics(q), expected, rtol=0, atol=1e-12)
    chain = arm_chain(q.shape[-1], torch.float64)
    torch.testing.assert_close(chain_forward_kinematics(q, chain), expected, rtol=0, atol=1e-12)


def test_joint_positions_by_hand():
    q = torch.tensor([0.0, PI / 2], dtype=torch.float64)
    expected = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(planar_joint_positions(q), expected, rtol=0, atol=1e-12)
    # link length scales every position
    torch.testing.assert_close(planar_joint_positions(q, 0.5), 0.5 * expected, rtol=0, atol=1e-12)


def test_urdf_at_zero_puts_end_effector_at_n():
    N = 26
    urdf = planar_arm_urdf(N)
    assert urdf.count('type="revolute"') == N and urdf.count('<axis xyz="0 0 1"/>') == N
    chain = arm_chain(N, torch.float64)
    assert chain.n_joints == N
    assert chain.get_joint_parameter_names() == [f"joint_{i}" for i in range(1, N + 1)]
    frames = chain.forward_kinematics(torch.zeros(1, N, dtype=torch.float64), end_only=False)
    ee = frames["end_effector"].get_matrix()[0]  # (4, 4)
    torch.testing.assert_close(ee[:3, 3], torch.tensor([N, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(ee[:3, :3], torch.eye(3, dtype=torch.float64))
    # joint i sits at (i - 1, 0, 0): joint 1 at the origin, unit links
    for i in (1, 2, 13, N):
        pos = frames[f"link_{i}"].get_matrix()[0, :3, 3]
        torch.testing.assert_close(pos, torch.tensor([i - 1.0, 0.0, 0.0], dtype=torch.float64))
    # rotating joint 1 by pi/2 swings the whole arm onto the y axis
    q = torch.zeros(1, N, dtype=torch.float64)
    q[0, 0] = PI / 2
    tip = chain.forward_kinematics(q).get_matrix()[0, :3, 3]
    torch.testing.assert_close(tip, torch.tensor([0.0, N, 0.0], dtype=torch.float64), rtol=0, atol=1e-12)


def test_arm_chain_is_cached_per_dtype():
    assert arm_chain(5, torch.float32) is arm_chain(5, torch.float32, "cpu")
    c64 = arm_chain(5, torch.float64)
    assert c64 is not arm_chain(5, torch.float32)
    assert c64.dtype == torch.float64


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


# ----------------------------------------------------------------------------- env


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


def test_draw_arm():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = ArmTrackingEnv()
    theta = 0.1 * torch.randn(26, 19, generator=torch.Generator().manual_seed(0))
    td = env.episode(theta)
    target = ellipse_target(26, 50)
    fig, ax = plt.subplots()
    out = draw_arm(ax, td["action"], target, every=5)
    assert out is ax
    lines = ax.get_lines()
    assert len(lines) == 11 + 2  # t = 0, 5, ..., 45 and the last (49); the target; the tip path
    tip_path = lines[-1].get_xydata()
    torch.testing.assert_close(
        torch.as_tensor(tip_path), planar_forward_kinematics(td["action"].double()), rtol=0, atol=1e-5
    )
    assert torch.allclose(torch.as_tensor(lines[-2].get_xydata()), target.double())
    assert ax.get_aspect() == 1.0
    plt.close(fig)


def test_plot_arm_writes_png(tmp_path):
    env = ArmTrackingEnv(num_joints=5, num_features=3, horizon=8)
    plot_arm(env, 0.1 * torch.ones(5, 3), tmp_path / "arm.png", title="five joints")
    data = (tmp_path / "arm.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert [f.name for f in tmp_path.iterdir()] == ["arm.png"]  # no temporary file left


def test_task_modules_do_not_import_matplotlib():
    """The figure code lives in torch_pepper.plotting and imports matplotlib only when drawing."""
    code = (
        "import sys\n"
        "import torch_pepper.tasks.arm, torch_pepper.tasks.bukin, torch_pepper.plotting\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'pybullet'))\n"
        "print(' '.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"imported: {proc.stdout.strip()} {proc.stderr[-2000:]}"
