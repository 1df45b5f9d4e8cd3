"""The NAO simulator's settings: one frozen dataclass from the env down to the worker processes."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from .model import NUM_STEPS

__all__ = ["NaoSimSettings"]

_INTS = ("solver_iterations", "check_every")


@dataclass(frozen=True)
class NaoSimSettings:
    """Physics, timing, fall test and reward shape of :class:`~torch_pepper.envs.nao.NaoSim`.

    The defaults are the settings every result of ``torch-pepper nao`` was measured with
    (see :mod:`torch_pepper.envs.nao` for what each one does). Frozen and picklable: the
    same object is handed to :class:`~torch_pepper.envs.nao.NaoOneLegEnv` and, through
    :class:`~torch_pepper.rollouts.nao.NaoRolloutPool`, to every worker process.

    >>> s = NaoSimSettings(hold_seconds=3.0)
    >>> s.n_move, s.n_hold, s.episode_steps
    (96, 720, 1200)
    """

    time_step: float = 1.0 / 240.0
    """s: the physics time step."""
    solver_iterations: int = 50
    """pybullet's ``numSolverIterations`` (pybullet's default). 25 makes a NAO iteration 0.72x
    as long but lowers the lifts the same commands give (docs/design.md, "nao")."""
    step_seconds: float = 0.4
    """s: the minimum-jerk ramp of one movement step."""
    hold_seconds: float = 2.0
    """s: the hold after the last step that tests balance (at least 2)."""
    position_gain: float = 0.3
    """``POSITION_CONTROL`` position gain of every motor."""
    velocity_gain: float = 1.0
    """``POSITION_CONTROL`` velocity gain of every motor."""
    friction: float = 1.0
    """lateral friction of the feet and the ground."""
    fall_tilt: float = 1.2
    """rad: a torso tilted further than this from its standing attitude has fallen."""
    fall_head_height: float = 0.3
    """m: a head centre below this has fallen (0.50 m standing)."""
    check_every: int = 4
    """the fall test runs every this many physics steps (and at the end of each phase)."""
    reward_scale: float = 0.01
    """m: ``r = exp(score / reward_scale)``."""
    centre_weight: float = 0.25
    """weight of the left sole's centre height in the score."""
    top_weight: float = 0.0
    """weight of the left sole's highest point in the score."""
    height_cap: float = 0.06
    """m: sole heights are capped at this before they are averaged (``inf``: no cap)."""
    head_weight: float = 0.5
    """weight of the head's drop below its standing height (never a gain for rising)."""
    fall_score: float = -0.1
    """m: the score of a fall at time 0 (a later fall scores up to 0.02 more)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            try:
                value = int(value) if f.name in _INTS else float(value)
            except (TypeError, ValueError):
                raise ValueError(f"NaoSimSettings.{f.name} must be a number, got {value!r}") from None
            if math.isnan(value):
                raise ValueError(f"NaoSimSettings.{f.name} is NaN: give a number")
            object.__setattr__(self, f.name, value)
        for name in ("time_step", "step_seconds", "reward_scale", "height_cap", "solver_iterations",
                     "check_every", "fall_tilt"):
            if getattr(self, name) <= 0:
                raise ValueError(f"NaoSimSettings.{name} must be > 0, got {getattr(self, name)}")
        if not math.isfinite(self.time_step) or not math.isfinite(self.step_seconds):
            raise ValueError("NaoSimSettings.time_step and step_seconds must be finite")
        if not 2.0 <= self.hold_seconds < math.inf:
            raise ValueError(f"hold_seconds must be >= 2 (the balance test) and finite, got {self.hold_seconds}")

    @property
    def n_move(self) -> int:
        """Physics steps of one movement step."""
        return max(1, round(self.step_seconds / self.time_step))

    @property
    def n_hold(self) -> int:
        """Physics steps of the hold after the last movement step."""
        return max(1, round(self.hold_seconds / self.time_step))

    @property
    def episode_steps(self) -> int:
        """Physics steps of a whole episode that does not fall."""
        return NUM_STEPS * self.n_move + self.n_hold
