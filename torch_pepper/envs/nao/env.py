"""NaoOneLegEnv: the batched torchrl env over :class:`~torch_pepper.envs.nao.NaoSim`."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from .camera import render_episode, render_posture
from .model import JOINT_NAMES, NUM_FEATURES, NUM_STEPS, actions_from_theta, nao_features
from .settings import NaoSimSettings
from .sim import NaoSim

__all__ = ["NaoOneLegEnv"]

_OBS_FLOAT = ("left_foot_height", "head_height", "held_seconds")
_OBS_BOOL = ("fallen", "blowup")


class NaoOneLegEnv(EnvBase):
    """Batched torchrl env: the NAO lifts its left foot and balances on the right one.

    See :mod:`torch_pepper.envs.nao` for action order, coupling, episode, observations and
    reward.

    Args:
        batch_size: ``[*B]`` independent robots (simulated one after another in one client).
        settings: the simulator's :class:`NaoSimSettings` (default: its defaults).
        seed: stored; the physics is deterministic and uses no randomness.
        device: of the TensorDicts (the physics runs on the CPU).
    """

    batch_locked = True

    def __init__(self, batch_size: Sequence[int] | torch.Size = (), *, settings: NaoSimSettings | None = None,
                 seed: int | None = None, device=None) -> None:
        super().__init__(batch_size=torch.Size(batch_size), device=device or "cpu")
        self.sim = NaoSim(settings)
        self.settings = self.sim.settings
        self.features = nao_features()
        self._elements = []
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        B = self.batch_size
        d = len(JOINT_NAMES)
        self.observation_spec = Composite(
            step=Bounded(1, NUM_STEPS + 1, shape=(*B, 1), dtype=torch.int64),
            features=Bounded(0.0, 1.0, shape=(*B, NUM_FEATURES), dtype=torch.float32),
            left_foot_height=Unbounded(shape=(*B, 1), dtype=torch.float32),
            head_height=Unbounded(shape=(*B, 1), dtype=torch.float32),
            held_seconds=Unbounded(shape=(*B, 1), dtype=torch.float32),
            fallen=Binary(n=1, shape=(*B, 1), dtype=torch.bool),
            blowup=Binary(n=1, shape=(*B, 1), dtype=torch.bool),
            shape=B,
        )
        low = torch.as_tensor(self.sim.lower - self.sim.stand, dtype=torch.float32).expand(*B, d)
        high = torch.as_tensor(self.sim.upper - self.sim.stand, dtype=torch.float32).expand(*B, d)
        self.action_spec = Bounded(low=low.clone(), high=high.clone(), shape=(*B, d), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Binary(n=1, shape=(*B, 1), dtype=torch.bool),
            terminated=Binary(n=1, shape=(*B, 1), dtype=torch.bool),
            truncated=Binary(n=1, shape=(*B, 1), dtype=torch.bool),
            shape=B,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed
        return seed

    # ---------------------------------------------------------------- helpers
    @property
    def _n(self) -> int:
        return int(math.prod(self.batch_size))

    def _obs_td(self, snapshots: list[tuple[int, bool, dict]], rewards: list[float] | None = None) -> TensorDict:
        """The observation TensorDict ``[*B]`` of one ``(step, done, obs)`` snapshot per robot."""
        B = self.batch_size
        steps = torch.tensor([t for t, _, _ in snapshots], dtype=torch.int64).reshape(*B, 1)
        out = {"step": steps, "features": self.features(steps.squeeze(-1)).to(torch.float32)}
        for key in _OBS_FLOAT:
            out[key] = torch.tensor([obs[key] for _, _, obs in snapshots], dtype=torch.float32).reshape(*B, 1)
        for key in _OBS_BOOL:
            out[key] = torch.tensor([obs[key] for _, _, obs in snapshots], dtype=torch.bool).reshape(*B, 1)
        done = torch.tensor([d for _, d, _ in snapshots], dtype=torch.bool).reshape(*B, 1)
        out["done"] = done
        out["terminated"] = done.clone()
        out["truncated"] = torch.zeros_like(done)
        if rewards is not None:
            out["reward"] = torch.tensor(rewards, dtype=torch.float32).reshape(*B, 1)
        return TensorDict(out, batch_size=B, device=self.device)

    def _snapshots(self) -> list[tuple[int, bool, dict]]:
        return [(el.t, el.done, el.obs) for el in self._elements]

    # ----------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self._n
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).tolist()
        if len(self._elements) != n:
            for el in self._elements:
                self.sim.release(el)
            self._elements = [self.sim.new_element() for _ in range(n)]
        else:
            for i in range(n):
                if mask is None or mask[i]:
                    self.sim.release(self._elements[i])
                    self._elements[i] = self.sim.new_element()
        return self._obs_td(self._snapshots())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().to("cpu", torch.float64).reshape(self._n, -1).numpy()
        rewards = [self.sim.advance(el, actions[i])["reward"] for i, el in enumerate(self._elements)]
        return self._obs_td(self._snapshots(), rewards)

    # ----------------------------------------------------------------- episodes
    def episode(self, theta: torch.Tensor) -> TensorDict:
        """Run whole episodes, one per leading index of ``theta`` ``(*batch, 26, p)``.

        Returns a TensorDict of batch ``[*batch, T]`` (last dim named "time") with
        ``"step"``, ``"features"``, ``"action"``, the next obs/reward/done under ``"next"``
        and ``("exploration", "theta")``. Steps after a fall repeat the last observation
        with reward 0 and done True. Requires ``theta.shape[:-2] == batch_size``.
        """
        theta = torch.as_tensor(theta)
        if tuple(theta.shape[:-2]) != tuple(self.batch_size):
            raise ValueError(
                f"theta has batch shape {tuple(theta.shape[:-2])}, the env {tuple(self.batch_size)}: "
                "give one (26, p) matrix per robot of the env"
            )
        out = self.episode_from_actions(actions_from_theta(theta).to(torch.float32))
        out.set(("exploration", "theta"), expand_theta(theta))
        return out

    def episode_from_actions(self, actions: torch.Tensor) -> TensorDict:
        """Like :meth:`episode` from per-step offsets ``(*batch, T, 26)``, without the theta key.

        Each robot's episode is simulated start to finish (:meth:`NaoSim.run_episode`), one
        after another, and the steps are laid out as ``T`` calls of :meth:`step` would give
        them (the same keys and values as a step-by-step rollout, to ~1e-7 m). The worker
        pools run this in each worker.
        """
        actions = torch.as_tensor(actions, dtype=torch.float32)
        if tuple(actions.shape[:-2]) != tuple(self.batch_size):
            raise ValueError(f"actions have batch shape {tuple(actions.shape[:-2])}, the env "
                             f"{tuple(self.batch_size)}: give one (T, 26) sequence per robot of the env")
        flat = actions.reshape(self._n, NUM_STEPS, -1).to(torch.float64).numpy()
        runs = [self.sim.run_episode(a) for a in flat]  # (n) lists of T + 1 snapshots
        steps = []
        for t in range(NUM_STEPS):
            td = self._obs_td([run[t] for run in runs])
            td.set("action", actions[..., t, :])
            after = [run[t + 1] for run in runs]
            td.set("next", self._obs_td(after, [obs["reward"] for _, _, obs in after]))
            steps.append(td)
        out = torch.stack(steps, dim=-1)
        out.names = [None] * (out.batch_dims - 1) + ["time"]
        return out

    # ---------------------------------------------------------------- rendering
    def render_pose(self, joint_offsets=None, *, simulate: bool = True, width: int = 320,
                    height: int = 240, theta: torch.Tensor | None = None) -> np.ndarray:
        """Image ``(height, width, 3)`` uint8 of the robot.

        With ``simulate`` (default): the pose at the end of the hold of the episode whose
        five steps all command ``joint_offsets`` (26,) -- or of the episode of ``theta``
        (26, p) if given. ``simulate=False``: the kinematic posture ``stand + offsets`` (of
        the last step) on the settled standing torso pose (no physics).
        """
        if theta is not None:
            acts = actions_from_theta(torch.as_tensor(theta, dtype=torch.float32)).double().numpy()
        else:
            off = np.zeros(len(JOINT_NAMES)) if joint_offsets is None else np.asarray(
                torch.as_tensor(joint_offsets, dtype=torch.float64))
            acts = np.broadcast_to(off, (NUM_STEPS, len(JOINT_NAMES)))
        if simulate:
            return render_episode(self.sim, acts, width, height)
        return render_posture(self.sim, acts[-1], width, height)

    def close(self, *, raise_if_closed: bool = True):  # noqa: D102
        if self.sim.cid >= 0:  # a closed client holds no states
            for el in self._elements:
                self.sim.release(el)
        self._elements = []
        self.sim.close()
        return super().close(raise_if_closed=raise_if_closed)


def expand_theta(theta: torch.Tensor) -> torch.Tensor:
    """``("exploration", "theta")`` of whole episodes: ``(*batch, 26, p)`` -> ``(*batch, T, 26, p)``."""
    return theta.unsqueeze(-3).expand(*theta.shape[:-2], NUM_STEPS, *theta.shape[-2:]).clone()
