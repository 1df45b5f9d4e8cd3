"""PGPE with ClipUp from the ``evotorch`` package (the ``[peers]`` extra) in the same ask/tell
form as the other searches: :class:`PGPESearch`.

PGPE (Sehnke et al. 2010) with ClipUp (Toklu, Liskowski & Srivastava 2020): evotorch's
functional ``pgpe`` / ``pgpe_tell`` (``evotorch.algorithms.functional``) take batched centres,
so all ``*B`` learners update in one call; a test checks it against evotorch's ``PGPE``
searcher. The rollouts come from evotorch's ``SymmetricSeparableGaussian.sample``, which gives
the same antithetic population (``mu + e_0, mu - e_0, mu + e_1, ...``) that ``pgpe_tell``
expects, from a generator of our own (see :mod:`torch_pepper.search.evotorch_adapter`).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor

from .evotorch_adapter import EvotorchSearch, SymmetricSeparableGaussian, pgpe, pgpe_tell

__all__ = ["PGPE_MAX_SPEED_RATIO", "PGPE_STDEV_LEARNING_RATE", "PGPESearch"]

#: PGPE's standard-deviation learning rate, the 0.1 of evotorch's PGPE examples (its gym
#: notebook: "stdev learning rate of 0.1 was used across all experiments" of the ClipUp paper).
PGPE_STDEV_LEARNING_RATE = 0.1

#: ClipUp's maximum speed as a share of the initial radius ``|sigma_0|`` (the Euclidean norm
#: of the initial standard-deviation vector), and its step size (``center_learning_rate``)
#: half the maximum speed: the rule of thumb of the ClipUp paper that evotorch's PGPE
#: examples use (``max_speed = radius_init / 15``, ``center_learning_rate = max_speed / 2``).
PGPE_MAX_SPEED_RATIO = 1.0 / 15.0


class PGPESearch(EvotorchSearch):
    """PGPE with ClipUp (Sehnke et al. 2010; Toklu et al. 2020) from evotorch's functional
    ``pgpe``, ``*B`` learners in one batched state.

    Each learner searches ``vec(Theta)`` (``n = d p`` dims) with ``H / 2`` antithetic pairs
    ``mu +- sigma * z`` (evotorch's ``SymmetricSeparableGaussian``), evotorch's
    ``"centered"`` ranking of the returns (maximised; ranks from -0.5 to 0.5), gradients
    divided by the number of pairs, the centre moved by ClipUp (momentum 0.9, maximum speed
    ``|sigma_0| / 15``, step ``max_speed / 2``, ``|sigma_0| = sqrt(n s0)`` the initial radius)
    and the standard deviations by plain gradient steps at rate 0.1, each limited to 20 % of
    its value per update (evotorch's ``stdev_max_change`` default). ``elites`` does not apply
    (every rollout counts by its rank).

    Args:
        mean0: ``(*B, d, p)`` initial centres.
        init_variance: ``s0``; the initial standard deviation is ``sqrt(s0)`` per parameter.
        rollouts: ``H``, the population size: even (antithetic pairs, as evotorch requires).
        seed: learner ``b`` draws from a generator seeded ``seed + b``.

    Attributes:
        state: evotorch's ``PGPEState``, the learners batched: centres ``(B, n)``, ClipUp's
            velocities ``(B, n)``, standard deviations ``(B, n)``.
    """

    label = "pgpe"

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, seed: int = 0) -> None:
        if isinstance(rollouts, int) and rollouts % 2:
            raise ValueError(f"pgpe samples antithetic pairs: rollouts H must be even, got {rollouts}")
        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, seed=seed)
        stdev = math.sqrt(init_variance)
        self.max_speed = PGPE_MAX_SPEED_RATIO * stdev * math.sqrt(self.n)  # the initial radius / 15
        self.state = pgpe(
            center_init=self.flat(mean0).clone(),
            center_learning_rate=self.max_speed / 2.0,
            stdev_learning_rate=PGPE_STDEV_LEARNING_RATE,
            objective_sense="max",
            ranking_method="centered",
            optimizer="clipup",
            optimizer_config={"max_speed": self.max_speed, "momentum": 0.9},
            stdev_init=torch.full((len(self.generators), self.n), stdev, dtype=self.dtype, device=self.device),
            symmetric=True,
        )  # stdev_max_change: evotorch's default, 0.2

    def _sample(self) -> tuple[Tensor, Tensor]:
        center, stdev = self._centre(), self._stdev()
        samples = [SymmetricSeparableGaussian({"mu": center[b], "sigma": stdev[b]}).sample(self.rollouts, generator=g)
                   for b, g in enumerate(self.generators)]
        return self._rollouts(torch.stack(samples))

    def _update(self, td: TensorDictBase, samples: Tensor) -> None:
        self.state = pgpe_tell(self.state, samples, self.flat_returns(td))

    def _centre(self) -> Tensor:
        return self.state.optimizer_state.center

    def _stdev(self) -> Tensor:
        return self.state.stdev

    def state_dict(self) -> dict:
        opt = self.state.optimizer_state
        return {"center": opt.center.clone(), "velocity": opt.velocity.clone(), "stdev": self.state.stdev.clone(),
                "generators": self._generator_states()}

    def load_state_dict(self, state: dict) -> None:
        self._set_generator_states(state["generators"])
        opt = self.state.optimizer_state._replace(center=state["center"].clone(), velocity=state["velocity"].clone())
        self.state = self.state._replace(optimizer_state=opt, stdev=state["stdev"].clone())
