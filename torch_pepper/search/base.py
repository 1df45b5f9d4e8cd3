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

__all__ = ["PeerSearch", "Search", "SearchSettings", "check_elites", "check_initial_variance", "checked_returns",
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


def check_elites(elites: int | None, rollouts: int) -> None:
    """A ValueError unless ``elites`` is None or a whole number ``1 <= k <= H`` (``rollouts``)."""
    if elites is not None and not (isinstance(elites, int) and 1 <= elites <= rollouts):
        raise ValueError(f"elites k={elites} must be between 1 and the number of rollouts H={rollouts}")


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

    def elites_or(self, default: int) -> int:
        """:attr:`elites`, or ``default`` where it is None."""
        return default if self.elites is None else self.elites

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
        exploration_centre: where ``pepper-adaptive`` measures the exploration from, the old
            mean's share ``c`` of ``(1 - c) M' + c M_old``; None for its default
            (:data:`~torch_pepper.search.ADAPTIVE_CENTRE`), see :class:`~torch_pepper.PePPERLoss`.
        mirrored: whether ``pepper-adaptive`` draws its rollouts in mirrored pairs
            (``Theta = M +- X``, see :class:`~torch_pepper.search.EMSearch`); None for its
            default (:data:`~torch_pepper.search.ADAPTIVE_MIRRORED`).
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
    exploration_centre: float | None = None
    mirrored: bool | None = None
    credit: str = "episode"
    mean0: Tensor | None = None
    seed: int = 0
    dtype: torch.dtype = torch.float32
    device: torch.device | str | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.rollouts, int) and self.rollouts >= 1):
            raise ValueError(f"rollouts H must be a whole number >= 1, got {self.rollouts!r}")
        check_elites(self.elites, self.rollouts)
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
