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

__all__ = ["EpisodeSource", "IterationHook", "Task", "evaluation"]


@runtime_checkable
class EpisodeSource(Protocol):
    """Plays rollouts: the seam where a simulator plugs in (batched on a GPU or many cores,
    or a torchrl env through :class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes`).

    ``episode(theta)``: ``theta`` ``(*B, H, d, p)``, one parameter matrix per rollout, held
    for its episode -> the episodes, a TensorDict ``[*B, H, T]`` with at least
    ``("next", "reward")`` (and ``("next", "done")`` where episodes end early; the EM
    algorithms also read ``"features"`` and ``"action"``).

    A source may also define ``evaluate(mean)``: the mean policies ``(*B, d, p)`` ->
    ``[*B, N, T]``, its evaluation episodes (other envs, seeds or counts than the rollouts').
    Without it, the evaluation is ``episode(mean[..., None, :, :])`` (:func:`evaluation`).

    >>> import torch
    >>> from tensordict import TensorDict
    >>> class Quadratic:  # one step, reward -|theta|^2
    ...     def episode(self, theta):
    ...         r = -(theta ** 2).sum((-1, -2))[..., None, None]  # (*B, H, T=1, 1)
    ...         return TensorDict({("next", "reward"): r}, batch_size=r.shape[:-1])
    >>> evaluation(Quadratic(), torch.ones(4, 2, 3)).batch_size
    torch.Size([4, 1, 1])
    """

    def episode(self, theta: Tensor) -> TensorDictBase: ...


def evaluation(source: EpisodeSource, mean: Tensor) -> TensorDictBase:
    """The evaluation episodes ``[*B, N, T]`` of the mean policies ``mean`` ``(*B, d, p)``:
    ``source.evaluate(mean)`` where the source defines it, else ``source.episode`` of one
    rollout per learner."""
    evaluate = getattr(source, "evaluate", None)
    return evaluate(mean) if evaluate is not None else source.episode(mean.unsqueeze(-3))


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
        on_iteration: optional :class:`IterationHook` (anything with its three methods).
        dtype: of the search's tensors.
        credit: what the env's rewards allow the algorithms that credit steps (an option
            ``credit``): ``"episode"``, or ``"features"`` where a step's reward depends on that
            step's action alone.

    The search's settings (weighting, temperature, space, ...) are the run's
    (:class:`~torch_pepper.experiment.RunConfig`), not the task's.
    """

    name: str
    env: EpisodeSource
    action_dim: int
    feature_dim: int
    metrics: Callable[[TensorDictBase, Any], dict[str, Tensor]] = lambda td, search: {}
    mean0: Callable[[int, torch.Generator], Tensor] | None = None
    on_iteration: IterationHook | None = None
    dtype: torch.dtype = torch.float32
    credit: str = "episode"

    def __post_init__(self) -> None:
        hook = self.on_iteration
        if hook is not None and not all(callable(getattr(hook, m, None)) for m in ("__call__", "state_dict", "load_state_dict")):
            raise TypeError(
                f"Task.on_iteration must be callable and have state_dict() and load_state_dict() "
                f"(subclass torch_pepper.experiment.IterationHook), got {hook!r}"
            )


