"""The 26-joint planar arm tracking task of thesis Sec. 4.1, as a batched TorchRL env.

At every step ``t = 1..T`` the action sets all ``N`` joint angles (radians) of the planar arm
of :mod:`torch_pepper.envs.arm_kinematics` and the reward is ``exp(-|x_ee - x*_t|)``, the
distance of the end-effector to a point ``x*_t`` moving on an ellipse (Eq. 4.1, 4.2).

- :func:`ellipse_target`: the target trajectory ``(T, 2)``.
- :class:`ArmTrackingEnv`: the torchrl ``EnvBase``; :meth:`ArmTrackingEnv.episode` is the
  vectorised whole-episode path for policies ``a_t = Theta phi_t``.

Shapes: ``N`` joints, ``p`` features, ``T`` steps, ``*S`` / ``*B`` any leading batch dims.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.common import EnvBase

from ..modules.time_features import GaussianTimeFeatures
from .arm_kinematics import arm_chain, chain_forward_kinematics, planar_forward_kinematics

__all__ = ["ArmTrackingEnv", "ellipse_target"]

_KINEMATICS = ("closed_form", "pytorch_kinematics")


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
            :class:`~torch_pepper.modules.time_features.GaussianTimeFeatures` (first centre at 1).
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
