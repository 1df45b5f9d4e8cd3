"""The 26-joint planar arm tracking task of thesis Sec. 4.1, as a batched TorchRL env.

A planar serial arm of ``N`` revolute joints (axis z), each followed by a link of unit
length, joint 1 at the origin: at zero angles the end-effector is at ``(N, 0, 0)``. At every
step ``t = 1..T`` the action sets all ``N`` joint angles (radians) and the reward is
``exp(-|x_ee - x*_t|)``, the distance of the end-effector to a point ``x*_t`` moving on an
ellipse (Eq. 4.1, 4.2).

Pieces:

- :func:`planar_arm_urdf`: the arm as URDF text, generated in code.
- :func:`arm_chain`: a ``pytorch_kinematics`` serial chain built from that URDF.
- :func:`planar_forward_kinematics`, :func:`planar_joint_positions`: the exact closed form
  (tested equal to the chain); :func:`chain_forward_kinematics`: the same through the chain.
- :func:`ellipse_target`: the target trajectory ``(T, 2)``.
- :class:`ArmTrackingEnv`: the torchrl ``EnvBase``; :meth:`ArmTrackingEnv.episode` is the
  vectorised whole-episode path for policies ``a_t = Theta phi_t``.

Shapes: ``N`` joints, ``p`` features, ``T`` steps, ``*S`` / ``*B`` any leading batch dims.
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.common import EnvBase

from torch_pepper.features import GaussianTimeFeatures

__all__ = [
    "ArmTrackingEnv",
    "arm_chain",
    "chain_forward_kinematics",
    "ellipse_target",
    "planar_arm_urdf",
    "planar_forward_kinematics",
    "planar_joint_positions",
]

_KINEMATICS = ("closed_form", "pytorch_kinematics")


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
    :class:`ArmTrackingEnv` clamps actions to them.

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


# --------------------------------------------------------------------------- target


def _ellipse(t: torch.Tensor, num_joints: int) -> torch.Tensor:
    """``t: (*S,)`` floating step indices -> target ``(*S, 2)`` (Eq. 4.1)."""
    w = 0.15 * t
    return torch.stack((torch.cos(w) + (num_joints - 2.5), 1.5 * torch.sin(w) + 2.0), dim=-1)


def ellipse_target(
    num_joints: int = 26,
    T: int = 50,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The target trajectory of the arm task (thesis Eq. 4.1).

    ``x*_t = (cos(0.15 t) + N - 2.5, 1.5 sin(0.15 t) + 2)`` for ``t = 1..T``.

    Returns:
        ``(T, 2)`` in ``dtype`` (default: torch's default float dtype).
    """
    dtype = torch.get_default_dtype() if dtype is None else dtype
    t = torch.arange(1, T + 1, dtype=dtype, device=device)
    return _ellipse(t, num_joints)


# --------------------------------------------------------------------------- env


class ArmTrackingEnv(EnvBase):
    """The planar arm tracking task (thesis Sec. 4.1) as a stateless, batched torchrl env.

    Each of the ``*batch`` sub-envs (``[*B, H]``: learners x rollouts, any shape including
    ``()``) runs one episode of ``T = horizon`` steps in lockstep. The action sets all joint
    angles; the reward of step ``t`` is ``exp(-distance)`` with ``distance`` the Euclidean
    distance of the end-effector to the target ``x*_t`` of :func:`ellipse_target`. The episode
    is done after step ``T``. The env is deterministic: the only state is the step counter,
    which travels in the tensordict (``"step"``).

    Keys (``*batch`` = ``env.batch_size``):

    - ``"step"``: int64 ``(*batch, 1)``, the 1-based index of the step the NEXT action is
      for (1 after reset, ``T + 1`` after the last step). Also the env's state.
    - ``"features"``: ``(*batch, p)``, ``GaussianTimeFeatures`` of ``"step"``.
    - ``"distance"``: ``(*batch, 1)``, the end-effector's distance to the target of the step
      just taken; after reset, the distance of the start configuration (all joints at 0) to
      the target of step 1.
    - ``"action"``: ``(*batch, N)`` joint angles in radians, unbounded.
    - ``"reward"``: ``(*batch, 1)`` ``exp(-distance)`` in ``(0, 1]``.
    - ``"done"``, ``"terminated"``: bool ``(*batch, 1)``, True after step ``T``.

    Keyword Args:
        num_joints: ``N``.
        horizon: ``T``.
        num_features, feature_variance, feature_spacing: ``p`` and the
            :class:`~torch_pepper.features.GaussianTimeFeatures` (first centre at 1).
        batch_size: ``*batch``.
        device: where every tensor lives (default CPU).
        kinematics: ``"closed_form"`` (exact, fast) or ``"pytorch_kinematics"`` (through
            :func:`arm_chain`); equal to float tolerance.
        dtype: floating dtype of features, actions, rewards and distances.
        seed: seed of the env's ``torch.Generator`` (``self.rng``); the dynamics use no
            randomness. Default: drawn from torch's global generator.

    Example:
        >>> env = ArmTrackingEnv(batch_size=(2, 3))
        >>> theta = torch.zeros(2, 3, 26, 19)
        >>> td = env.episode(theta)
        >>> td.batch_size, td.names[-1]
        (torch.Size([2, 3, 50]), 'time')
        >>> td["next", "reward"].shape
        torch.Size([2, 3, 50, 1])
    """

    batch_locked = True

    def __init__(
        self,
        *,
        num_joints: int = 26,
        horizon: int = 50,
        num_features: int = 19,
        feature_variance: float = 3.0,
        feature_spacing: float = 3.0,
        batch_size: tuple[int, ...] | torch.Size = (),
        device: torch.device | str | None = None,
        kinematics: str = "closed_form",
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        if kinematics not in _KINEMATICS:
            raise ValueError(f"kinematics must be one of {_KINEMATICS}, got {kinematics!r}")
        if num_joints < 1 or horizon < 1:
            raise ValueError(f"num_joints and horizon must be >= 1, got {num_joints}, {horizon}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be floating, got {dtype}")
        device = torch.device("cpu") if device is None else torch.device(device)
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.num_joints = int(num_joints)
        self.horizon = int(horizon)
        self.num_features = int(num_features)
        self.kinematics = kinematics
        self.dtype = dtype
        # a submodule: EnvBase.to(device) (nn.Module.to) moves its buffer
        self.features = GaussianTimeFeatures(
            num_features, variance=feature_variance, spacing=feature_spacing
        ).to(device=self.device, dtype=dtype)
        self._make_spec()
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    # ----------------------------------------------------------------- specs

    def _make_spec(self) -> None:
        B = self.batch_size
        step = Bounded(low=1, high=self.horizon + 1, shape=(*B, 1), dtype=torch.int64)
        self.observation_spec = Composite(
            step=step,
            features=Bounded(low=0.0, high=1.0, shape=(*B, self.num_features), dtype=self.dtype),
            distance=Unbounded(shape=(*B, 1), dtype=self.dtype),
            shape=B,
        )
        self.state_spec = Composite(step=step.clone(), shape=B)
        self.action_spec = Unbounded(shape=(*B, self.num_joints), dtype=self.dtype)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=self.dtype)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            shape=B,
        )

    def _set_seed(self, seed: int | None) -> None:
        rng = torch.Generator(device=self.device)
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        self.rng = rng

    # ----------------------------------------------------------------- maths

    def forward_kinematics(self, q: torch.Tensor) -> torch.Tensor:
        """``q: (*S, N)`` -> end-effector ``(*S, 2)`` with the env's ``kinematics``."""
        if self.kinematics == "closed_form":
            return planar_forward_kinematics(q)
        return chain_forward_kinematics(q, arm_chain(self.num_joints, q.dtype, q.device))

    def target(self, step: torch.Tensor) -> torch.Tensor:
        """``step: (*S,)`` 1-based step indices -> target ``(*S, 2)`` in the env's dtype."""
        return _ellipse(step.to(self.dtype), self.num_joints)

    def _phi(self, step: torch.Tensor) -> torch.Tensor:
        """``step: (*S,)`` -> features ``(*S, p)`` in the env's dtype."""
        return self.features(step.to(self.dtype))

    def _distance(self, q: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """``q: (*S, N)``, ``step: (*S,)`` (broadcastable) -> distance ``(*S, 1)``."""
        diff = self.forward_kinematics(q) - self.target(step)
        return torch.linalg.vector_norm(diff, dim=-1, keepdim=True)

    # ----------------------------------------------------------------- torchrl API

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        B = self.batch_size
        step = torch.ones((*B, 1), dtype=torch.int64, device=self.device)
        q0 = torch.zeros((1, self.num_joints), dtype=self.dtype, device=self.device)
        d0 = self._distance(q0, step.new_ones(1))  # (1, 1): start configuration vs target 1
        done = torch.zeros((*B, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "step": step,
                "features": self._phi(step.squeeze(-1)),
                "distance": d0.reshape(1).expand(*B, 1).clone(),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=B,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        step = tensordict["step"]  # (*batch, 1)
        q = tensordict["action"].to(self.dtype)  # (*batch, N)
        distance = self._distance(q, step.squeeze(-1))  # (*batch, 1)
        done = step >= self.horizon
        next_step = step + 1
        return TensorDict(
            {
                "step": next_step,
                "features": self._phi(next_step.squeeze(-1)),
                "distance": distance,
                "reward": torch.exp(-distance),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    # ----------------------------------------------------------------- fast path

    def episode(self, theta: torch.Tensor) -> TensorDictBase:
        """Whole episodes of the linear policies ``a_t = Theta phi_t``, vectorised.

        The same data as ``env.rollout(T, policy)`` for a policy writing
        ``action = theta @ features`` and ``("exploration", "theta")``, computed in one
        batched matmul and one forward-kinematics call over all steps.

        Args:
            theta: ``(*batch, N, p)``, one parameter matrix per episode. Its leading shape
                sets the output's batch (it need not equal ``env.batch_size``).

        Returns:
            a TensorDict of batch ``[*batch, T]`` (last dim named ``"time"``) with
            ``"step"`` int64 ``(.., 1)`` (1..T), ``"features"`` ``(.., p)``, ``"distance"``
            ``(.., 1)``, ``"done"``, ``"terminated"`` (all False), ``"action"`` ``(.., N)``,
            ``("exploration", "theta")`` ``(*batch, T, N, p)``, and under ``"next"``:
            ``"step"`` (2..T+1), ``"features"``, ``"distance"``, ``"reward"``, ``"done"``,
            ``"terminated"`` (True at step T). ``"features"``, ``"step"``, the done flags and
            ``("exploration", "theta")`` are broadcast (expanded) views: clone before
            writing into them in place.
        """
        N, p, T = self.num_joints, self.num_features, self.horizon
        if theta.shape[-2:] != (N, p):
            raise ValueError(f"theta must be (*batch, {N}, {p}), got {tuple(theta.shape)}")
        theta = theta.to(device=self.device, dtype=self.dtype)
        batch = theta.shape[:-2]
        steps = torch.arange(1, T + 2, dtype=torch.int64, device=self.device)  # (T + 1,)
        phi_all = self._phi(steps)  # (T + 1, p)
        phi = phi_all[:-1]  # (T, p)
        # Far from every centre the float32 features are subnormal (down to ~1e-45), which
        # makes CPU GEMMs several times slower; their share of any action is below float
        # resolution, so the matmul operand has them flushed to 0 (the observed "features"
        # stay exact).
        tiny = torch.finfo(phi.dtype).tiny
        phi_mm = torch.where(phi.abs() < tiny, torch.zeros_like(phi), phi)
        action = torch.matmul(phi_mm, theta.transpose(-1, -2))  # (*batch, T, N)
        distance = self._distance(action, steps[:-1])  # (*batch, T, 1)
        q0 = torch.zeros((1, N), dtype=self.dtype, device=self.device)
        d0 = self._distance(q0, steps[:1]).expand(*batch, 1, 1)  # (*batch, 1, 1)
        step_col = steps.unsqueeze(-1)  # (T + 1, 1)
        is_last = (step_col[:-1] >= T).expand(*batch, T, 1)
        not_done = torch.zeros((), dtype=torch.bool, device=self.device).expand(*batch, T, 1)
        bt = (*batch, T)
        td = TensorDict(
            {
                "step": step_col[:-1].expand(*bt, 1),
                "features": phi.expand(*bt, p),
                "distance": torch.cat((d0, distance[..., :-1, :]), dim=-2),
                "done": not_done,
                "terminated": not_done,
                "action": action,
                "exploration": {"theta": theta.unsqueeze(-3).expand(*bt, N, p)},
                "next": {
                    "step": step_col[1:].expand(*bt, 1),
                    "features": phi_all[1:].expand(*bt, p),
                    "distance": distance,
                    "reward": torch.exp(-distance),
                    "done": is_last,
                    "terminated": is_last,
                },
            },
            batch_size=torch.Size(bt),
            device=self.device,
        )
        return td.refine_names(..., "time")
