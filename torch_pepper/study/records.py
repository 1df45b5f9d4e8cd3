"""The names the study keeps in its Optuna storage, and the checks of what a robot tells.

Study user attributes (shown by the dashboard): :data:`SPEC` (the :class:`StudySpec`) and
:data:`PROGRESS` (``{"iteration", "told": {slot: [trial id, return, rewards]}, "buffer"}``,
written in one call: the commit point of every tell and every update; the update reads the
rewards from it). Study system attributes: the
search's state of the current iteration, ``state<buffer>:*`` (:func:`~.connect.write_blob`;
two buffers, so that an update killed half-way leaves the committed one whole). Trial user
attributes: :data:`ITERATION`, :data:`SLOT`, :data:`THETA`, :data:`DEADLINE` (at ask),
:data:`REWARDS` (at tell: the rollout counts as told from then), :data:`FAIL_REASON`, and on
the trial whose tell completed an iteration :data:`MEAN` with :data:`UPDATED_TO`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = [
    "DEADLINE",
    "FAIL_REASON",
    "ITERATION",
    "MEAN",
    "PROGRESS",
    "REWARDS",
    "SLOT",
    "SPEC",
    "THETA",
    "UPDATED_TO",
    "Rollout",
    "checked_rewards",
]

SPEC = "torch_pepper.spec"
PROGRESS = "torch_pepper.progress"
ITERATION = "iteration"
SLOT = "slot"
THETA = "theta"
DEADLINE = "deadline"
REWARDS = "rewards"
FAIL_REASON = "fail_reason"
MEAN = "mean"
UPDATED_TO = "updated_to"


@dataclass(frozen=True)
class Rollout:
    """One rollout handed to a robot (one Optuna trial).

    Attributes:
        id: the Optuna trial's id (``FrozenTrial._trial_id``, the dashboard's ``trial_id``;
            unique in the storage), which ``tell`` and ``fail`` take.
        iteration: the update it belongs to (0: drawn around the initial mean).
        slot: its index ``h`` among the iteration's ``H`` rollouts.
        theta: ``d x p`` nested lists, the parameters held for the episode.
        actions: ``T x d`` nested lists, ``Theta phi(t)`` clipped to the bounds.
        deadline: the Unix time after which it is handed out again if not told.
    """

    id: int
    iteration: int
    slot: int
    theta: list
    actions: list
    deadline: float

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "iteration": self.iteration, "slot": self.slot, "theta": self.theta,
                "actions": self.actions, "deadline": self.deadline}


def checked_rewards(steps: int, rewards: Any = None, total: Any = None) -> list[float]:
    """The told rewards as ``T`` finite floats: ``rewards`` (``T`` numbers), or the return
    ``total`` credited to the whole episode (at its last step, so that every step's
    reward-to-go is the return). A ValueError says what is wrong and what to give.

    >>> checked_rewards(3, total=2.0)
    [0.0, 0.0, 2.0]
    >>> checked_rewards(3, [1, 2])
    Traceback (most recent call last):
    ...
    ValueError: rewards has 2 values but the study's episodes have T=3 steps; ...
    """
    if (rewards is None) == (total is None):
        raise ValueError(f"tell needs either 'rewards' ({steps} per-step numbers) or 'return' (one number), not "
                         f"{'both' if rewards is not None else 'neither'}")
    if total is not None:
        if isinstance(total, bool) or not isinstance(total, (int, float)):
            raise ValueError(f"the return must be a number, got {total!r}")
        rewards = [0.0] * (steps - 1) + [total]
    if isinstance(rewards, (str, bytes)) or not hasattr(rewards, "__len__"):
        raise ValueError(f"rewards must be a list of {steps} numbers, got {rewards!r}")
    if len(rewards) != steps:
        raise ValueError(f"rewards has {len(rewards)} values but the study's episodes have T={steps} steps; tell "
                         f"one reward per step, or the episode's return as 'return'")
    out = []
    for t, r in enumerate(rewards):
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r):
            raise ValueError(f"reward {t} is {r!r}, not a finite number: tell finite rewards (a failed rollout "
                             "with fail, optionally with --reward R as its return)")
        out.append(float(r))
    return out
