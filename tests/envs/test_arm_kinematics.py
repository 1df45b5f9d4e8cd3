"""The arm's URDF and forward kinematics (``envs/arm_kinematics.py``): pytorch-kinematics vs
closed form vs by hand."""

from __future__ import annotations

import math

import pytest
import torch

from torch_pepper.envs.arm_kinematics import (
    arm_chain,
    chain_forward_kinematics,
    planar_arm_urdf,
    planar_forward_kinematics,
    planar_joint_positions,
)

torch.set_num_threads(1)


PI = math.pi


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
