"""The NAO task's reward, its sole heights and its one success rule (no physics engine here).

A step's reward is 0 except at the episode's last step (or its fall):

- no fall: ``r = exp(score / reward_scale)`` with ``score = mean_hold(min(h_low, cap))
  + centre_weight * mean_hold(min(h_centre, cap)) + top_weight * mean_hold(min(h_top, cap))
  + head_weight * min(0, h_head_end - h_head_stand)`` (:func:`lift_reward`);
- a fall after ``tau`` of the episode's ``L`` physics steps:
  ``r = exp((fall_score + 0.02 tau / L) / reward_scale)`` (:func:`fall_reward`).

The settings are those of :class:`~torch_pepper.envs.nao.NaoSimSettings`.
"""

from __future__ import annotations

import math

import numpy as np

from .settings import NaoSimSettings

__all__ = ["LIFT_HEIGHT", "SUCCESS_SECONDS", "HoldRecord", "fall_reward", "lift_reward", "sole_heights",
           "succeeded"]

LIFT_HEIGHT = 0.03
"""m: the left sole counts as lifted (``held_seconds``, a success) at or above this height."""
SUCCESS_SECONDS = 1.0
"""s: a success holds the lifted sole at least this long."""


def succeeded(left_foot_height, held_seconds, fallen):
    """The task's success rule: the left sole >= 3 cm up, held there >= 1 s, no fall.

    Works elementwise on floats, NumPy arrays or tensors of one shape (``fallen``: bool or
    0/1) and returns a bool or a bool array/tensor of that shape.

    >>> succeeded(0.04, 1.5, False), succeeded(0.04, 0.5, 0.0), succeeded(0.05, 2.0, 1.0)
    (True, False, False)
    """
    return (left_foot_height >= LIFT_HEIGHT) & (held_seconds >= SUCCESS_SECONDS) & (fallen == 0)


def sole_heights(origin_z: float, z_row: np.ndarray, corners: np.ndarray, centre: np.ndarray
                 ) -> tuple[float, float, float]:
    """m: lowest point, centre and highest point of a sole above the ground (z = 0).

    Args:
        origin_z: height of the foot link's frame origin.
        z_row: ``(3,)`` the world-z row of the link's rotation matrix (the z components of
            its axes), so that a point ``x`` of the link frame is at height
            ``origin_z + x @ z_row``.
        corners: ``(4, 3)`` the sole's corners in the link frame.
        centre: ``(3,)`` the sole's centre in the link frame.

    >>> corners = np.array([[sx, sy, -0.05] for sx in (-1, 1) for sy in (-1, 1)])
    >>> sole_heights(0.05, np.array([0.0, 0.0, 1.0]), corners, np.array([0.0, 0.0, -0.05]))
    (0.0, 0.0, 0.0)
    """
    z = origin_z + corners @ z_row  # (4,)
    return float(z.min()), float(origin_z + centre @ z_row), float(z.max())


class HoldRecord:
    """The left sole's heights over the hold after the last step, one physics step at a time.

    ``best``: the longest run of physics steps with the lowest point >= :data:`LIFT_HEIGHT`;
    ``low``/``centre``/``top``: the sums of the heights capped at ``cap``; ``n``: steps.
    """

    __slots__ = ("cap", "run", "best", "low", "centre", "top", "n")

    def __init__(self, cap: float) -> None:
        self.cap = cap
        self.run = self.best = self.n = 0
        self.low = self.centre = self.top = 0.0

    def add(self, low: float, centre: float, top: float) -> None:
        """One physics step's sole heights (m), as :func:`sole_heights` gives them."""
        self.run = self.run + 1 if low >= LIFT_HEIGHT else 0
        self.best = max(self.best, self.run)
        self.low += min(low, self.cap)
        self.centre += min(centre, self.cap)
        self.top += min(top, self.cap)
        self.n += 1

    def held_seconds(self, time_step: float) -> float:
        """s: the longest time the sole stayed lifted."""
        return self.best * time_step


def lift_reward(hold: HoldRecord, head_change: float, settings: NaoSimSettings) -> float:
    """The reward of an episode that did not fall (``head_change``: m, end of the hold minus standing).

    Each centimetre of sustained sole height multiplies it by ``e`` (at the default
    ``reward_scale``); the head term only punishes a head lower than when standing.
    """
    s, n = settings, hold.n
    score = (
        hold.low / n
        + s.centre_weight * hold.centre / n
        + s.top_weight * hold.top / n
        + s.head_weight * min(0.0, head_change)
    )
    return math.exp(min(score / s.reward_scale, 80.0))  # capped: never inf


def fall_reward(physics_steps_done: int, settings: NaoSimSettings) -> float:
    """The reward of an episode that fell after ``physics_steps_done`` physics steps:
    a clear penalty (~e^-10 against ~1 for standing still), still ordered (a later fall is better)."""
    frac = physics_steps_done / settings.episode_steps
    return math.exp((settings.fall_score + 0.02 * frac) / settings.reward_scale)
