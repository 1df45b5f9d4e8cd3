"""What every search offers the runner and the tasks: :class:`Search`; the ask/tell skeleton
of the peers, :class:`PeerSearch`; and the shared build settings :class:`SearchSettings`."""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor

__all__ = ["NoOptions", "PeerSearch", "Search", "SearchSettings", "check_elites", "check_initial_variance", "checked_returns",
           "episode_returns"]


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


def check_elites(elites: int | None, rollouts: int, owner: str = "") -> None:
    """A ValueError unless ``elites`` is None or a whole number ``1 <= k <= H`` (``rollouts``);
    the message names ``owner`` (e.g. ``"RunConfig."``) before ``elites``."""
    if elites is not None and (isinstance(elites, bool) or not (isinstance(elites, int) and 1 <= elites <= rollouts)):
        raise ValueError(f"{owner}elites k={elites} must be between 1 and the number of rollouts H={rollouts}")


def checked_returns(td: TensorDictBase, batch_shape: Sequence[int], rollouts: int, dtype: torch.dtype) -> Tensor:
    """:func:`episode_returns` as ``(*B, H)`` of ``dtype``; a ValueError if any is NaN or infinite."""
    returns = episode_returns(td).to(dtype).reshape(*batch_shape, rollouts)
    if not torch.isfinite(returns).all():
        raise ValueError("returns contain NaN or infinite values: the rollout data is broken")
    return returns


def _elites_or(self, default: int) -> int:
    """``self.elites``, or ``default`` where it is None (the searches' and the settings' method)."""
    return default if self.elites is None else self.elites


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


class PeerSearch(Search):
    """The ask/tell skeleton of the peers (every search but the EM ones): the settings they
    share, checked, and the pairing of each :meth:`tell` with one :meth:`ask`.

    A subclass implements :meth:`_sample` (this iteration's rollouts, and what its update
    needs of them) and :meth:`_update`; :meth:`ask` and :meth:`tell` call them, and
    :meth:`tell` without a matching :meth:`ask` is a RuntimeError. ``mean0`` sets the learners
    ``*B``, the parameter shape ``d x p``, the dtype and the device: :attr:`shape`,
    :attr:`batch_shape`, :attr:`dtype`, :attr:`device`.

    Args:
        mean0: ``(*B, d, p)``, the initial mean.
        init_variance: ``s0`` per parameter, positive and finite.
        rollouts: ``H`` per iteration, at least :attr:`min_rollouts`.
        elites: ``k``, the best rollouts an update uses (``1 <= k <= H``), or None: the
            algorithm's default, or all rollouts where it has no elites.
        seed: of the search's random draws.

    Class attributes:
        label: the algorithm's name in error messages.
        variance_meaning: what ``s0`` sets, for the message of a bad ``s0``.
        min_rollouts: the fewest rollouts it can update from.
    """

    label = "search"
    variance_meaning = ""
    min_rollouts = 1

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, elites: int | None = None,
                 seed: int = 0) -> None:
        check_initial_variance(self.label, init_variance, self.variance_meaning)
        if not (isinstance(rollouts, int) and rollouts >= self.min_rollouts):
            plural = "s" if self.min_rollouts > 1 else ""
            raise ValueError(f"{self.label} needs at least {self.min_rollouts} rollout{plural} H per iteration, "
                             f"got {rollouts!r}")
        check_elites(elites, rollouts)
        self.shape = mean0.shape  # (*B, d, p)
        self.dtype, self.device = mean0.dtype, mean0.device
        self.init_variance, self.rollouts, self.elites, self.seed = float(init_variance), rollouts, elites, int(seed)
        self._pending: Any = None  # what the last ask() left for tell(), None once told

    @property
    def batch_shape(self) -> torch.Size:
        """``*B``, the learners."""
        return self.shape[:-2]

    elites_or = _elites_or

    def ask(self) -> Tensor:
        theta, self._pending = self._sample()
        return theta

    def tell(self, td: TensorDictBase) -> Any:
        if self._pending is None:
            raise RuntimeError(f"{type(self).__name__}.tell() without a matching ask()")
        out = self._update(td, self._pending)
        self._pending = None
        return out

    def returns(self, td: TensorDictBase) -> Tensor:
        """``(*B, H)``: each rollout's return (:func:`checked_returns`), in :attr:`dtype`."""
        return checked_returns(td, self.batch_shape, self.rollouts, self.dtype)

    @abc.abstractmethod
    def _sample(self) -> tuple[Tensor, Any]:
        """``(theta, pending)``: the ``(*B, H, d, p)`` rollouts :meth:`ask` returns, and what
        :meth:`_update` needs of them (not None)."""

    @abc.abstractmethod
    def _update(self, td: TensorDictBase, pending: Any) -> Any:
        """The update from the rollouts ``td`` ``[*B, H, T]`` of the :meth:`_sample` that left
        ``pending``."""


@dataclass(frozen=True)
class SearchSettings:
    """The settings every algorithm shares (the baselines are never weakened: they get the
    same rollouts, elites and initial exploration); an algorithm's own options are its
    entry's ``options`` class (:class:`~torch_pepper.search.Algorithm`).

    Attributes:
        action_dim, feature_dim: ``d``, ``p``.
        batch_shape: ``*B``, the independent learners (trials).
        rollouts: ``H`` per iteration, ``>= 1``.
        elites: ``k``, ``1 <= k <= H``, the best rollouts an update uses, or None for the
            algorithm's own default (REPS: every rollout; top-k: ``H / 2``; CMA-ES: pycma's
            ``popsize // 2``).
        init_variance: ``s0`` per parameter, positive and finite.
        mean0: optional ``(*B, d, p)`` initial mean (default zero).
        seed: of the search's random draws.
        dtype, device: of the search's tensors.

    Raises:
        ValueError: ``rollouts``, ``elites`` or ``init_variance`` out of range.
    """

    action_dim: int
    feature_dim: int
    batch_shape: Sequence[int]
    rollouts: int
    elites: int | None
    init_variance: float
    mean0: Tensor | None = None
    seed: int = 0
    dtype: torch.dtype = torch.float32
    device: torch.device | str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.rollouts, bool) or not (isinstance(self.rollouts, int) and self.rollouts >= 1):
            raise ValueError(f"rollouts H must be a whole number >= 1, got {self.rollouts!r}")
        check_elites(self.elites, self.rollouts)
        check_initial_variance("the search", self.init_variance)

    elites_or = _elites_or

    def initial_mean(self) -> Tensor:
        """``(*B, d, p)``: :attr:`mean0`, or zeros."""
        if self.mean0 is not None:
            return self.mean0
        return torch.zeros(*self.batch_shape, self.action_dim, self.feature_dim, dtype=self.dtype,
                           device=self.device)


@dataclass(frozen=True)
class NoOptions:
    """The options of an algorithm that has none beyond :class:`SearchSettings`."""
