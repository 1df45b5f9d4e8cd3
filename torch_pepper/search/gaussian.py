"""The base of the peers that perturb one mean per learner with Gaussian draws of their own
generator (PI^BB, PI^2, ARS): :class:`GaussianSearch`."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import PeerSearch

__all__ = ["GaussianSearch", "check_eliteness"]


def check_eliteness(eliteness: float) -> float:
    """``h`` of the PI^2 family's probabilities ``exp(-h s)`` as a float; a ValueError unless
    it is positive and finite."""
    if not (math.isfinite(eliteness) and eliteness > 0):
        raise ValueError(f"the eliteness h must be a positive number, got {eliteness!r}")
    return float(eliteness)


class GaussianSearch(PeerSearch):
    """A :class:`~torch_pepper.search.base.PeerSearch` that owns its mean ``(*B, d, p)`` (a
    copy of ``mean0``) and one ``torch.Generator`` seeded ``seed`` on ``mean0``'s device, from
    which :meth:`draw` takes the standard normal perturbations.

    A subclass writes :meth:`_sample` (from :meth:`draw`) and :meth:`_update` (setting
    ``self._mean``), and names in :attr:`state_fields` the tensor attributes of its own that a
    checkpoint must hold (e.g. a variance); :meth:`state_dict` holds those, ``"mean"`` and
    ``"generator"``. ``tests/test_new_peer.py`` holds a whole peer on this base in a dozen lines.

    Args: those of :class:`~torch_pepper.search.base.PeerSearch` (``mean0``,
    ``init_variance``, ``rollouts``, ``elites``, ``seed``).
    """

    #: The names of the subclass's tensor attributes that :meth:`state_dict` holds.
    state_fields: tuple[str, ...] = ()

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, elites: int | None = None,
                 seed: int = 0) -> None:
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, elites=elites, seed=seed)
        self._mean = mean0.clone()
        self.generator = torch.Generator(device=mean0.device).manual_seed(self.seed)

    @property
    def mean(self) -> Tensor:
        return self._mean

    def draw(self, count: int | None = None) -> Tensor:
        """``(*B, count, d, p)`` standard normal draws of :attr:`generator` (``count``: ``H``
        unless given), in the mean's dtype and on its device."""
        count = self.rollouts if count is None else count
        return torch.randn(*self.batch_shape, count, *self.shape[-2:], generator=self.generator, dtype=self.dtype,
                           device=self.device)

    def state_dict(self) -> dict:
        state = {"mean": self._mean.clone(), "generator": self.generator.get_state()}
        state.update({name: getattr(self, name).clone() for name in self.state_fields})
        return state

    def load_state_dict(self, state: dict) -> None:
        self._mean = state["mean"].clone()
        for name in self.state_fields:
            setattr(self, name, state[name].clone())
        self.generator.set_state(state["generator"])
        self._pending = None
