"""The planar arm of thesis Sec. 4.1: its URDF, generated in code, and its forward kinematics.

A planar serial arm of ``N`` revolute joints (axis z), each followed by a link of unit
length, joint 1 at the origin: at zero angles the end-effector is at ``(N, 0, 0)``.

- :func:`planar_arm_urdf`: the arm as URDF text.
- :func:`arm_chain`: a ``pytorch_kinematics`` serial chain built from that URDF, the
  kinematics of record; :func:`chain_forward_kinematics`: the end-effector through it.
- :func:`planar_forward_kinematics`, :func:`planar_joint_positions`: the exact closed form,
  tested equal to the chain (the env's fast default, and the joints the Fig. 4.1 drawing
  needs).

Shapes: ``N`` joints, ``*S`` any leading batch dims.
"""

from __future__ import annotations

import functools
from typing import Any

import torch

__all__ = [
    "arm_chain",
    "chain_forward_kinematics",
    "planar_arm_urdf",
    "planar_forward_kinematics",
    "planar_joint_positions",
]


# --------------------------------------------------------------------------- URDF / chain


def _num(x: float) -> str:
    return format(float(x), ".17g")


def planar_arm_urdf(num_joints: int = 26, link_length: float = 1.0) -> str:
    """URDF text of a planar serial arm of ``num_joints`` revolute joints.

    Links: ``base_link``, then ``link_1 .. link_N`` and a fixed ``end_effector`` link at the
    tip. Joints: ``joint_1 .. joint_N`` of type ``revolute`` with axis z; ``joint_1`` sits at
    the origin, ``joint_i`` (i >= 2) at ``(link_length, 0, 0)`` in ``link_{i-1}``'s frame;
    ``end_effector_joint`` (fixed) at ``(link_length, 0, 0)`` in ``link_N``'s frame. At zero
    angles the end-effector is at ``(N * link_length, 0, 0)``.

    Every link carries a minimal visual (a cylinder along x for the arm links) and inertial
    (1 kg, a thin rod's inertia). The joint limits are ``[-pi, pi]``: they cover every
    configuration (the kinematics is ``2 pi``-periodic in each angle); nothing here or in
    :class:`~torch_pepper.envs.ArmTrackingEnv` clamps actions to them.

    Args:
        num_joints: ``N >= 1``.
        link_length: length of every link.

    Returns:
        the URDF document as a string (robot name ``planar_arm_<N>``).
    """
    n = int(num_joints)
    if n < 1:
        raise ValueError(f"num_joints must be >= 1, got {num_joints}")
    if link_length <= 0:
        raise ValueError(f"link_length must be > 0, got {link_length}")
    L = _num(link_length)
    half = _num(link_length / 2.0)
    rod = _num(link_length**2 / 12.0)  # thin rod about its centre, 1 kg
    tiny = "1e-06"
    parts = [
        '<?xml version="1.0"?>',
        f'<robot name="planar_arm_{n}">',
        '  <link name="base_link">',
        '    <visual><geometry><box size="0.2 0.2 0.1"/></geometry></visual>',
        "    <inertial>",
        '      <mass value="1.0"/>',
        f'      <inertia ixx="{tiny}" ixy="0" ixz="0" iyy="{tiny}" iyz="0" izz="{tiny}"/>',
        "    </inertial>",
        "  </link>",
    ]
    for i in range(1, n + 1):
        parent = "base_link" if i == 1 else f"link_{i - 1}"
        offset = "0 0 0" if i == 1 else f"{L} 0 0"
        parts += [
            f'  <link name="link_{i}">',
            "    <visual>",
            f'      <origin xyz="{half} 0 0" rpy="0 1.5707963267948966 0"/>',
            f'      <geometry><cylinder radius="0.05" length="{L}"/></geometry>',
            "    </visual>",
            "    <inertial>",
            f'      <origin xyz="{half} 0 0" rpy="0 0 0"/>',
            '      <mass value="1.0"/>',
            f'      <inertia ixx="{tiny}" ixy="0" ixz="0" iyy="{rod}" iyz="0" izz="{rod}"/>',
            "    </inertial>",
            "  </link>",
            f'  <joint name="joint_{i}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="link_{i}"/>',
            f'    <origin xyz="{offset}" rpy="0 0 0"/>',
            '    <axis xyz="0 0 1"/>',
            '    <limit lower="-3.141592653589793" upper="3.141592653589793"'
            ' effort="100.0" velocity="10.0"/>',
            "  </joint>",
        ]
    parts += [
        '  <link name="end_effector">',
        '    <visual><geometry><sphere radius="0.05"/></geometry></visual>',
        "    <inertial>",
        '      <mass value="0.001"/>',
        f'      <inertia ixx="{tiny}" ixy="0" ixz="0" iyy="{tiny}" iyz="0" izz="{tiny}"/>',
        "    </inertial>",
        "  </link>",
        '  <joint name="end_effector_joint" type="fixed">',
        f'    <parent link="link_{n}"/>',
        '    <child link="end_effector"/>',
        f'    <origin xyz="{L} 0 0" rpy="0 0 0"/>',
        "  </joint>",
        "</robot>",
    ]
    return "\n".join(parts) + "\n"


@functools.lru_cache(maxsize=32)
def _cached_chain(num_joints: int, link_length: float, dtype: torch.dtype, device: torch.device):
    import pytorch_kinematics as pk

    chain = pk.build_serial_chain_from_urdf(planar_arm_urdf(num_joints, link_length), "end_effector")
    return chain.to(dtype=dtype, device=device)


def arm_chain(
    num_joints: int = 26,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    *,
    link_length: float = 1.0,
):
    """The arm of :func:`planar_arm_urdf` as a ``pytorch_kinematics.SerialChain``.

    Built with ``pk.build_serial_chain_from_urdf(urdf, "end_effector")`` and moved to
    ``dtype``/``device``. Cached per ``(num_joints, link_length, dtype, device)``: the
    returned chain is shared, so do not call ``.to`` on it (``Chain.to`` works in place);
    ask for the dtype/device you need instead.

    Its ``forward_kinematics(th)`` takes ``th: (B, N)`` and returns the end-effector's
    ``Transform3d`` (``get_matrix()``: ``(B, 4, 4)``).
    """
    dev = torch.device("cpu") if device is None else torch.device(device)
    return _cached_chain(int(num_joints), float(link_length), dtype, dev)


# --------------------------------------------------------------------------- kinematics


def planar_joint_positions(q: torch.Tensor, link_length: float = 1.0) -> torch.Tensor:
    """Positions of every joint and of the tip of the planar arm, closed form.

    Args:
        q: ``(*S, N)`` joint angles in radians.
        link_length: length of every link.

    Returns:
        ``(*S, N + 1, 2)``: row 0 is joint 1 (the origin), row ``i`` the end of link ``i``;
        row ``N`` is the end-effector. ``x_i = L sum_{j<=i} cos(q_1 + ... + q_j)``, same with
        ``sin`` for ``y``.
    """
    phi = torch.cumsum(q, dim=-1)  # (*S, N) absolute link angles
    steps = link_length * torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1)  # (*S, N, 2)
    origin = steps.new_zeros((*steps.shape[:-2], 1, 2))
    return torch.cat((origin, torch.cumsum(steps, dim=-2)), dim=-2)


def planar_forward_kinematics(q: torch.Tensor, link_length: float = 1.0) -> torch.Tensor:
    """End-effector position of the planar arm, exact closed form.

    ``x = L sum_i cos(c_i)``, ``y = L sum_i sin(c_i)`` with ``c = cumsum(q)``.

    Args:
        q: ``(*S, N)`` joint angles in radians.
        link_length: length of every link.

    Returns:
        ``(*S, 2)`` end-effector ``(x, y)``.

    >>> import math
    >>> xy = planar_forward_kinematics(torch.tensor([math.pi / 2, 0.0], dtype=torch.float64))
    >>> xy.round(decimals=12) + 0.0  # (0, 2): both links along y
    tensor([0., 2.], dtype=torch.float64)
    >>> planar_forward_kinematics(torch.zeros(4, 3)).shape
    torch.Size([4, 2])
    """
    phi = torch.cumsum(q, dim=-1)  # (*S, N)
    return link_length * torch.stack((torch.cos(phi).sum(-1), torch.sin(phi).sum(-1)), dim=-1)


def chain_forward_kinematics(q: torch.Tensor, chain: Any = None) -> torch.Tensor:
    """End-effector ``(x, y)`` through a ``pytorch_kinematics`` chain.

    Args:
        q: ``(*S, N)`` joint angles in radians.
        chain: a serial chain with ``N`` joints; default ``arm_chain(N, q.dtype, q.device)``.

    Returns:
        ``(*S, 2)``: the first two coordinates of the end-effector frame's translation.
    """
    *S, n = q.shape
    if chain is None:
        chain = arm_chain(n, q.dtype, q.device)
    if q.numel() == 0:
        return q.new_zeros((*S, 2))
    # pytorch_kinematics takes a flat (B, N) batch
    pose = chain.forward_kinematics(q.reshape(-1, n)).get_matrix()  # (B, 4, 4)
    return pose[:, :2, 3].reshape(*S, 2)
