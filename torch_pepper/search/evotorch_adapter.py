"""What the evotorch adapters (:mod:`torch_pepper.search.nes`, :mod:`torch_pepper.search.pgpe`)
share: evotorch's pieces, imported once, and :class:`EvotorchSearch`.

Nothing of either algorithm is re-implemented: the samples, the gradients, the ranking and
the updates are evotorch's own. Every rollout is drawn with evotorch's own samplers
(``Distribution.sample``) from one ``torch.Generator`` per learner (seed ``seed + b``):
evotorch's functional ``pgpe_ask`` would draw from torch's global generator instead, which a
checkpoint could not hold apart from the rest of the program.

Importing this module imports evotorch (about 1.7 s beyond torch, as it imports ray and
pandas); the registry imports it only when ``snes`` or ``pgpe`` is built. Nothing here starts
ray or any other process: no ``Problem`` is made, every sample and update runs in this
process.
"""

from __future__ import annotations

import abc
import math
import warnings

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .base import PeerSearch

with warnings.catch_warnings():  # evotorch 0.6 compiles helpers with torch.jit.script when imported
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=DeprecationWarning)
    from evotorch.algorithms.functional import pgpe, pgpe_tell
    from evotorch.distributions import ExpSeparableGaussian, SymmetricSeparableGaussian

__all__ = ["EvotorchSearch", "ExpSeparableGaussian", "SymmetricSeparableGaussian", "pgpe", "pgpe_tell"]


class EvotorchSearch(PeerSearch):
    """A :class:`~torch_pepper.search.base.PeerSearch` over evotorch: each learner searches
    ``vec(Theta)`` (``n = d p`` dims) and draws from its own generator, seeded ``seed + b``
    for learner ``b`` of the ``*B`` flattened (:attr:`generators`). A subclass samples
    ``(B, H, n)`` and returns :meth:`_rollouts` of it from :meth:`_sample`; its
    :meth:`_update` gets the samples back and reads :meth:`flat_returns`; it gives its mean
    and standard deviations as ``(B, n)`` (``_centre``, ``_stdev``). ``elites`` does not
    apply (evotorch weighs every rollout by its rank).

    Args: ``mean0`` ``(*B, d, p)``, ``init_variance`` (the initial standard deviation is
    ``sqrt(s0)`` per parameter), ``rollouts`` (``H``, the population size, ``>= 2``),
    ``seed``.
    """

    label = "evotorch"
    variance_meaning = " (its initial standard deviation is sqrt(s0))"
    min_rollouts = 2

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, seed: int = 0) -> None:
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, seed=seed)
        self.n = mean0.shape[-2] * mean0.shape[-1]
        learners = math.prod(self.batch_shape)
        self.generators = [torch.Generator(device=self.device).manual_seed(self.seed + b) for b in range(learners)]

    def flat(self, x: Tensor) -> Tensor:
        """``(*B, d, p) -> (B, n)``."""
        return x.reshape(-1, self.n)

    def flat_returns(self, td: TensorDictBase) -> Tensor:
        """``(B, H)``: :meth:`returns`, the learners flattened."""
        return self.returns(td).reshape(-1, self.rollouts)

    def _rollouts(self, samples: Tensor) -> tuple[Tensor, Tensor]:
        """``samples`` ``(B, H, n)`` as ``(theta (*B, H, d, p), samples)``, what :meth:`_sample` returns."""
        return samples.reshape(*self.batch_shape, self.rollouts, *self.shape[-2:]), samples

    @property
    def mean(self) -> Tensor:
        return self._centre().reshape(self.shape)

    @property
    def stdev(self) -> Tensor:
        """``(*B, d, p)``: each parameter's exploration standard deviation."""
        return self._stdev().reshape(self.shape)

    @abc.abstractmethod
    def _centre(self) -> Tensor:
        """``(B, n)``: each learner's mean."""

    @abc.abstractmethod
    def _stdev(self) -> Tensor:
        """``(B, n)``: each learner's standard deviations."""

    def _generator_states(self) -> list:
        return [g.get_state() for g in self.generators]

    def _set_generator_states(self, states: list) -> None:
        if len(states) != len(self.generators):
            raise ValueError(f"the state holds {len(states)} learners' generators, this search has "
                             f"{len(self.generators)}: build it with the checkpoint's settings")
        for g, s in zip(self.generators, states):
            g.set_state(s)
        self._pending = None
