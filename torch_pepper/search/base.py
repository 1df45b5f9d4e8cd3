"""What every search offers the runner and the tasks: :class:`Search`, and the shared
build settings :class:`SearchSettings`."""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor

__all__ = ["Search", "SearchSettings", "check_initial_variance", "checked_returns", "episode_returns"]


def episode_returns(td: TensorDictBase, reward_key=("next", "reward")) -> Tensor:
    """Total reward of every rollout of a batch ``[*B, H, T]`` -> ``(*B, H)``, masked steps out."""
    from ..functional import valid_mask

    r = td.get(reward_key).squeeze(-1)
    done = td.get(("next", "done"), None)
    if done is not None:
        r = torch.where(valid_mask(done.squeeze(-1)), r, torch.zeros_like(r))
    return r.sum(-1)


def check_initial_variance(algorithm: str, s0: float, meaning: str = "") -> None:
    """A ValueError unless ``s0`` is a positive finite number, naming the algorithm and what its
    ``s0`` sets (``meaning``, e.g. ``" (its step size is sqrt(s0))"``)."""
    if isinstance(s0, bool) or not (isinstance(s0, (int, float)) and math.isfinite(s0) and s0 > 0):
        raise ValueError(f"{algorithm} needs a positive finite initial variance s0{meaning}, got {s0!r}")


def checked_returns(td: TensorDictBase, batch_shape: Sequence[int], rollouts: int, dtype: torch.dtype) -> Tensor:
    """:func:`episode_returns` as ``(*B, H)`` of ``dtype``; a ValueError if any is NaN or infinite."""
    returns = episode_returns(td).to(dtype).reshape(*batch_shape, rollouts)
    if not torch.isfinite(returns).all():
        raise ValueError("returns contain NaN or infinite values: the rollout data is broken")
    return returns


class Search(abc.ABC):
    """An episodic policy search in ask/tell form, ``*B`` independent learners at once::

        theta = search.ask()          # (*B, H, d, p): each rollout's parameters, held per episode
        td = env.episode(theta)       # TensorDict [*B, H, T]
        search.tell(td)               # the update
        search.mean                   # (*B, d, p): the mean policy, evaluated like the others'

    :meth:`state_dict` holds everything a checkpoint needs to continue the search exactly
    (parameters and random generator). :attr:`latent_dims` and :attr:`principal_direction`
    are what the runner and the tasks read beside the mean; a search without such a notion
    keeps the defaults (None).
    """

    @abc.abstractmethod
    def ask(self) -> Tensor:
        """``(*B, H, d, p)``: the parameters of this iteration's rollouts."""

    @abc.abstractmethod
    def tell(self, td: TensorDictBase) -> Any:
        """Update from the rollouts of the last :meth:`ask`, a TensorDict ``[*B, H, T]``."""

    @property
    @abc.abstractmethod
    def mean(self) -> Tensor:
        """``(*B, d, p)``: the mean policy's parameters."""

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """Everything needed to continue exactly (a checkpoint pickles it)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> None:
        """Continue from a :meth:`state_dict` of a search built with the same settings."""

    @property
    def latent_dims(self) -> Tensor | None:
        """``(*B,)``: each learner's number of latent exploration directions, or None if the
        search has none (``results.json`` records its mean over the learners)."""
        return None

    @property
    def principal_direction(self) -> Tensor | None:
        """``(*B, d)``: each learner's main exploration direction in action space (not
        normalised), or None if the search has none (Fig. 4.10 draws it)."""
        return None


def _positive_finite(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class SearchSettings:
    """The settings every algorithm's builder receives (the baselines are never weakened:
    they get the same rollouts, elites and initial exploration).

    Attributes:
        action_dim, feature_dim: ``d``, ``p``.
        batch_shape: ``*B``, the independent learners (trials).
        rollouts: ``H`` per iteration. elites: ``k``, the best rollouts an update uses, or
            None for the algorithm's own default (REPS: every rollout; top-k: ``H / 2``;
            CMA-ES: pycma's ``popsize // 2``).
        init_variance: ``s0`` per parameter (rad^2).
        latent_dim: PePPER's ``n`` or ``"auto"``.
        temperature: ``lambda`` of the reward transform ``exp(-lambda cost)``, None if the
            rewards are already >= 0.
        variance_floor: lower bound of every exploration variance after an update.
        estep: PePPER's E-step order, ``"new-mean"`` or ``"old-mean"``.
        weighting: how the EM searches weigh their rollouts: ``"topk"`` (the thesis: the
            ``k`` best, by reward-to-go; rewards must be ``>= 0`` or pass through
            ``temperature``) or ``"reps"`` (episode-based REPS under the KL bound ``epsilon``:
            returns of any sign and scale). ``pepper-adaptive`` and CMA-ES keep their own.
        epsilon: the REPS KL bound of ``weighting="reps"``.
        space: where the EM searches fit their exploration: ``"action"`` (the thesis's: every
            step's action ``a_t = Theta phi_t`` is a sample) or ``"parameter"`` (each rollout's
            recorded ``Theta_h``, its columns the samples: for features that differ between
            rollouts, such as observations), see :class:`~torch_pepper.PePPERLoss`.
        step_size: ``pepper-adaptive``'s step-size rule on top of EM: ``"csa"`` (cumulative
            step-size adaptation, its default) or None (EM alone, its behaviour before CSA),
            see :class:`~torch_pepper.PePPERLoss`.
        credit: how REPS credits the steps of a rollout (``pepper-adaptive``):
            ``"episode"`` for tasks with dynamics, ``"features"`` for tasks whose step reward
            depends on that step's action alone (see :class:`~torch_pepper.PePPERLoss`).
        mean0: optional ``(*B, d, p)`` initial mean (default zero).
        seed: of the search's generator.
        dtype, device: of the search's tensors.
    """

    action_dim: int
    feature_dim: int
    batch_shape: Sequence[int]
    rollouts: int
    elites: int | None
    init_variance: float
    latent_dim: int | str = 1
    temperature: float | None = None
    variance_floor: float = 1e-6
    estep: str = "new-mean"
    weighting: str = "topk"
    epsilon: float = 1.0
    space: str = "action"
    step_size: str | None = "csa"
    credit: str = "episode"
    mean0: Tensor | None = None
    seed: int = 0
    dtype: torch.dtype = torch.float32
    device: torch.device | str | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.rollouts, int) and self.rollouts >= 1):
            raise ValueError(f"rollouts H must be a whole number >= 1, got {self.rollouts!r}")
        if self.elites is not None and not (isinstance(self.elites, int) and 1 <= self.elites <= self.rollouts):
            raise ValueError(
                f"elites k={self.elites} must be between 1 and the number of rollouts H={self.rollouts}"
            )
        _positive_finite("init_variance", self.init_variance)

    def elites_or(self, default: int) -> int:
        """:attr:`elites`, or ``default`` where it is None."""
        return default if self.elites is None else self.elites

    def initial_mean(self) -> Tensor:
        """``(*B, d, p)``: :attr:`mean0`, or zeros."""
        if self.mean0 is not None:
            return self.mean0
        return torch.zeros(*self.batch_shape, self.action_dim, self.feature_dim, dtype=self.dtype,
                           device=self.device)
