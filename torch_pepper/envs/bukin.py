"""The sixth Bukin function (thesis Sec. 4.3, Eq. 4.3) as a one-step batched torchrl env."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["bukin6", "BukinEnv", "BUKIN_OPTIMUM"]

#: The global minimum, f(-10, 1) = 0.
BUKIN_OPTIMUM = (-10.0, 1.0)


def bukin6(xy: Tensor) -> Tensor:
    """``f(x, y) = 100 sqrt(|y - 0.01 x^2|) + 0.01 |x + 10|`` (4.3) for ``xy: (*S, 2)`` -> ``(*S,)``.

    >>> float(bukin6(torch.tensor([-10.0, 1.0], dtype=torch.float64)))
    0.0
    """
    x, y = xy[..., 0], xy[..., 1]
    return 100.0 * torch.sqrt(torch.abs(y - 0.01 * x * x)) + 0.01 * torch.abs(x + 10.0)


class BukinEnv(EnvBase):
    """A black-box objective in env form: one step, action = the point ``(x, y)``.

    Batch ``[*B, H]`` (learners x samples). The feature is the constant ``phi = 1`` (``p = 1``,
    ``T = 1``), so ``Theta`` (``(2, 1)``) is the point itself. The reward is ``-f(x, y)`` (a
    signed reward; EM losses take it through the exponential transform with a temperature),
    and ``"f"`` is reported in the next observation.
    """

    batch_locked = True

    def __init__(self, *, batch_size: Sequence[int] = (), device=None, dtype=torch.float32) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.dtype = dtype
        bs = self.batch_size
        self.observation_spec = Composite(
            step=Bounded(1, 2, shape=(*bs, 1), dtype=torch.int64, device=self.device),
            features=Unbounded(shape=(*bs, 1), dtype=dtype, device=self.device),
            f=Unbounded(shape=(*bs, 1), dtype=dtype, device=self.device),
            shape=bs,
            device=self.device,
        )
        self.action_spec = Unbounded(shape=(*bs, 2), dtype=dtype, device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=dtype, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        bs, dev = self.batch_size, self.device
        return TensorDict(
            {
                "step": torch.ones(*bs, 1, dtype=torch.int64, device=dev),
                "features": torch.ones(*bs, 1, dtype=self.dtype, device=dev),
                "f": torch.zeros(*bs, 1, dtype=self.dtype, device=dev),
                "done": torch.zeros(*bs, 1, dtype=torch.bool, device=dev),
                "terminated": torch.zeros(*bs, 1, dtype=torch.bool, device=dev),
            },
            batch_size=bs,
            device=dev,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        f = bukin6(tensordict["action"]).unsqueeze(-1)
        done = torch.ones_like(f, dtype=torch.bool)
        return TensorDict(
            {
                "step": tensordict["step"] + 1,
                "features": tensordict["features"],
                "f": f,
                "reward": -f,
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:  # deterministic: nothing to seed
        pass

    def episode(self, theta: Tensor) -> TensorDict:
        """The whole (one-step) episode for ``theta: (*batch, 2, 1)`` -> TensorDict ``[*batch, 1]``."""
        xy = theta[..., 0]  # (*batch, 2)
        f = bukin6(xy)[..., None, None]  # (*batch, 1, 1)
        bs = (*theta.shape[:-2], 1)
        done = torch.ones(bs + (1,), dtype=torch.bool, device=theta.device)
        return TensorDict(
            {
                "step": torch.ones(bs + (1,), dtype=torch.int64, device=theta.device),
                "features": torch.ones(bs + (1,), dtype=theta.dtype, device=theta.device),
                "action": xy.unsqueeze(-2),
                ("next", "reward"): -f,
                ("next", "f"): f,
                ("next", "done"): done,
                ("next", "terminated"): done.clone(),
                ("exploration", "theta"): theta.unsqueeze(-3),
            },
            batch_size=bs,
        )
