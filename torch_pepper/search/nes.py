"""SNES from the ``evotorch`` package (the ``[peers]`` extra) in the same ask/tell form as the
other searches: :class:`SNESSearch` (PGPE is :mod:`torch_pepper.search.pgpe`).

SNES (Schaul, Glasmachers & Schmidhuber 2011): evotorch's ``SNES`` searcher is a thin loop
over its ``ExpSeparableGaussian`` distribution (``sample``, ``compute_gradients``,
``update_parameters`` with learning rates ``{"mu": ..., "sigma": ...}``, no optimiser, no
bounds on the standard deviation). :class:`SNESSearch` drives that distribution with the same
calls, one per learner, so that ask and tell can be separate steps (the searcher's ``step()``
fuses the update with the next sampling and evaluation, and evaluates through a ``Problem``);
a test checks that it follows the ``SNES`` searcher's trajectory exactly. What the adapters
share (and what importing evotorch costs) is :mod:`torch_pepper.search.evotorch_adapter`.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .evotorch_adapter import EvotorchSearch, ExpSeparableGaussian

__all__ = ["SNESSearch", "snes_learning_rates"]


def snes_learning_rates(n: int) -> dict:
    """SNES's default learning rates for ``n`` dimensions, as evotorch's ``SNES`` searcher
    sets them (Schaul et al. 2011): ``{"mu": 1.0, "sigma": 0.2 (3 + ln n) / sqrt(n)}``. A test
    checks them against the searcher's."""
    return {"mu": 1.0, "sigma": 0.2 * (3 + math.log(n)) / math.sqrt(n)}


class SNESSearch(EvotorchSearch):
    """Separable NES (Schaul et al. 2011) from evotorch, ``*B`` learners.

    Each learner is evotorch's ``ExpSeparableGaussian`` over ``vec(Theta)`` (``n = d p``
    dims): ``H`` samples ``mu + sigma * z``, utilities from evotorch's ``"nes"`` ranking (the
    ``SNES`` searcher's default: ``max(0, ln(H/2 + 1) - ln(rank))``, normalised, minus
    ``1/H``) of the returns (maximised), natural-gradient steps ``mu += eta_mu sum u s`` and
    ``sigma *= exp(eta_sigma / 2 sum u (z^2 - 1))`` with :func:`snes_learning_rates`.
    ``elites`` does not apply (every rollout gets a utility by its rank).

    Args:
        mean0: ``(*B, d, p)`` initial means (``mu``).
        init_variance: ``s0``; the initial standard deviation is ``sqrt(s0)`` per parameter.
        rollouts: ``H``, the population size (``>= 2``).
        seed: learner ``b`` draws from a generator seeded ``seed + b``.

    Attributes:
        mu, sigma: ``(B, n)``, each learner's mean and standard deviations.
    """

    label = "snes"

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, seed: int = 0) -> None:
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, seed=seed)
        self.learning_rates = snes_learning_rates(self.n)
        self.mu = self.flat(mean0).clone()
        self.sigma = torch.full_like(self.mu, math.sqrt(init_variance))

    def _distribution(self, b: int) -> ExpSeparableGaussian:
        return ExpSeparableGaussian({"mu": self.mu[b], "sigma": self.sigma[b]})

    def _sample(self) -> tuple[Tensor, Tensor]:
        samples = [self._distribution(b).sample(self.rollouts, generator=g) for b, g in enumerate(self.generators)]
        return self._rollouts(torch.stack(samples))

    def _update(self, td: TensorDictBase, samples: Tensor) -> None:
        returns = self.flat_returns(td)
        mu, sigma = [], []
        for b in range(len(self.generators)):
            dist = self._distribution(b)
            grads = dist.compute_gradients(samples[b], returns[b], objective_sense="max", ranking_method="nes")
            new = dist.update_parameters(grads, learning_rates=self.learning_rates)
            mu.append(new.mu)
            sigma.append(new.sigma)
        self.mu, self.sigma = torch.stack(mu), torch.stack(sigma)

    def _centre(self) -> Tensor:
        return self.mu

    def _stdev(self) -> Tensor:
        return self.sigma

    def state_dict(self) -> dict:
        return {"mu": self.mu.clone(), "sigma": self.sigma.clone(), "generators": self._generator_states()}

    def load_state_dict(self, state: dict) -> None:
        self._set_generator_states(state["generators"])
        self.mu, self.sigma = state["mu"].clone(), state["sigma"].clone()
