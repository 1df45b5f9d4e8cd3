"""What the loop needs of a task: :class:`Task` (the env and its numbers), the episodes'
source (:class:`EpisodeSource`) and the per-iteration hook (:class:`IterationHook`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from torch import Tensor

from ..search import Search

__all__ = ["EpisodeSource", "IterationHook", "Task"]


@runtime_checkable
class EpisodeSource(Protocol):
    """Plays rollouts: ``episode(theta)`` with ``theta`` ``(*B, H, d, p)`` (one parameter
    matrix per rollout, held for its episode) gives the episodes as a TensorDict
    ``[*B, H, T]`` with at least ``("next", "reward")`` and ``("next", "done")``. The mean
    policy's evaluation calls it with ``H = 1`` (an env that plays ``N`` evaluation episodes
    per policy may return ``[*B, N, T]``)."""

    def episode(self, theta: Tensor) -> TensorDictBase: ...


class IterationHook:
    """``Task.on_iteration``: called after every update as ``hook(algo, iteration, search, td)``
    (``td``: that iteration's rollouts ``[*B, H, T]``), e.g. to keep what the figures show.

    Its :meth:`state_dict` is checkpointed with the run, after every algorithm and within
    one, and :meth:`load_state_dict` restores it on every resume (also of a run whose
    algorithms all finished), so a task can always draw its figures from it once
    :func:`~torch_pepper.experiment.run_task` returns. A hook that keeps nothing needs only ``__call__``.
    """

    def __call__(self, algo: str, iteration: int, search: Search, td: TensorDictBase) -> None:
        pass

    def start(self, algo: str) -> None:
        """Called when an algorithm starts afresh (not on its resume), before its first
        episode: a hook that keeps per-algorithm state resets it here."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def merge(self, algo: str, state: dict, trials: tuple[int, int] | None = None) -> None:
        """Take in what a copy of this hook learnt of ``algo`` in a worker process
        (``run_task(workers=N)``), from the copy's :meth:`state_dict`: of all its trials, or
        (``trials=(lo, hi)``) of the trials ``lo..hi-1``, which the copy saw as learners
        ``0..hi-lo-1``. A hook that keeps state must override it to run in parallel
        (:func:`~torch_pepper.experiment.run_task` refuses one that does not); one that keeps nothing needs nothing."""


@dataclass
class Task:
    """What the runner needs of a task.

    Attributes:
        name: ``"arm"``, ``"bukin"``, ... (``results.json``'s ``"task"``).
        env: the :class:`EpisodeSource` of the rollouts and of the evaluations.
        action_dim, feature_dim: ``d``, ``p``.
        metrics: maps the mean policy's episode (``[*B, 1, T]``) and the search to per-trial
            metrics ``{name: (*B,)}`` (the return is always added).
        mean0: optional ``(trials, generator) -> (trials, d, p)`` initial means.
        temperature: ``lambda`` of the exponential reward transform, None if the rewards
            are already >= 0.
        on_iteration: optional :class:`IterationHook` (anything with its three methods).
        dtype: of the search's tensors.
        weighting: how the EM algorithms weigh rollouts, ``"topk"`` (the thesis) or ``"reps"``
            (signed returns), see :class:`~torch_pepper.search.SearchSettings`.
        space: where the EM algorithms fit their exploration, ``"action"`` (the thesis) or
            ``"parameter"`` (the rollouts' ``Theta``), see :class:`~torch_pepper.search.SearchSettings`.
        credit: how an algorithm whose registry entry declares ``credit`` (``pepper-adaptive``'s
            REPS) credits the steps of a rollout: ``"episode"``, or ``"features"`` (only for
            tasks where a step's reward depends on that step's action alone), see
            :class:`~torch_pepper.search.SearchSettings`.
    """

    name: str
    env: EpisodeSource
    action_dim: int
    feature_dim: int
    metrics: Callable[[TensorDictBase, Any], dict[str, Tensor]] = lambda td, search: {}
    mean0: Callable[[int, torch.Generator], Tensor] | None = None
    temperature: float | None = None
    on_iteration: IterationHook | None = None
    dtype: torch.dtype = torch.float32
    weighting: str = "topk"
    space: str = "action"
    credit: str = "episode"

    def __post_init__(self) -> None:
        hook = self.on_iteration
        if hook is not None and not all(callable(getattr(hook, m, None)) for m in ("__call__", "state_dict", "load_state_dict")):
            raise TypeError(
                f"Task.on_iteration must be callable and have state_dict() and load_state_dict() "
                f"(subclass torch_pepper.experiment.IterationHook), got {hook!r}"
            )


