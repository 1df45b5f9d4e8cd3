"""The settings of :func:`torch_pepper.train`: :class:`TrainConfig`, checked before any env is built."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass


from ..envs.feature_transforms import FEATURE_KINDS
from ..names import DEFAULT_ALGORITHM, DEFAULT_FEATURES, SPACES, missing_extra
from ..objectives.weighting import make_weighting
from ..search.pepper_adaptive import ADAPTIVE_EPSILON
from .config import RunConfig

__all__ = ["TrainConfig"]


@dataclass
class TrainConfig:
    """The settings of :func:`train`, checked before any env is built.

    Attributes:
        algorithm: a name of :data:`torch_pepper.names.ALGORITHMS`, or several; default
            ``pepper-adaptive``, the recommended one (``torch-pepper gym``'s default too).
        features: ``"observation"`` (the default, as for ``torch-pepper gym``: feedback, a
            linear policy of the normalised state), ``"time"`` (open loop: a movement over
            the episode), ``"time+observation"``.
        iterations, rollouts, trials, seed: as on the command line (``trials`` independent
            learners, batched).
        elites: how many of the best rollouts an update uses; None: each algorithm's own
            default (REPS: all; top-k: half; CMA-ES: pycma's ``popsize // 2``).
        max_steps: ``T``; default the env's own time limit (a ``StepCounter`` or a Gymnasium
            ``max_episode_steps``), or with time features alone, for an env without one, the
            length of a probe episode of zero actions (with a warning; an env whose probe does
            not end within :data:`~torch_pepper.rollouts.setup.PROBE_STEPS` steps is refused).
            Episodes end at ``T`` or earlier, when the env says done.
        eval_episodes: episodes per evaluation of a mean policy; its return and length are
            their means.
        common_starts: common random numbers for envs with random starts: the rollouts of an
            iteration all start from one seed, a new one each iteration, and the evaluation's
            episodes from the same fixed seeds every time (a Gymnasium env under torchrl's
            ``GymWrapper`` only; see :class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes`).
        num_features, observation_keys: of the feature transforms
            (:func:`~torch_pepper.envs.feature_transform`).
        latent_dim: PePPER's ``n``; default ``ceil(d / 2)``.
        init_variance: ``s0`` per parameter; default
            :func:`~torch_pepper.rollouts.setup.default_init_variance` (the first actions'
            standard deviation is a quarter of the action range).
        weighting: ``"reps"`` (default: episode-based REPS, KL bound 1, returns of any sign
            and scale, no setting to choose) or ``"topk"`` (the thesis's: the best rollouts
            by reward-to-go; the rewards must be ``>= 0``, or pass ``temperature=lambda`` for
            the exponential transform ``exp(lambda (r - max r))``). ``pepper-adaptive`` and
            CMA-ES keep their own weighting.
        space: where the EM algorithms fit their exploration: ``"parameter"`` (each rollout's
            ``Theta``; the default with observation features, which differ from rollout to
            rollout) or ``"action"`` (every step's action, the thesis's; the default with time
            features alone, which every rollout shares).
        variance_floor, estep, device, checkpoint_every: as on the command line.
    """

    algorithm: str | Sequence[str] = DEFAULT_ALGORITHM
    features: str = DEFAULT_FEATURES
    iterations: int = 100
    rollouts: int = 20
    elites: int | None = None
    trials: int = 1
    seed: int = 0
    max_steps: int | None = None
    eval_episodes: int = 1
    common_starts: bool = False
    num_features: int | None = None
    observation_keys: Sequence | None = None
    latent_dim: int | str | None = None
    init_variance: float | None = None
    weighting: str = "reps"
    temperature: float | None = None
    space: str | None = None
    variance_floor: float = 1e-6
    estep: str = "new-mean"
    device: str = "cpu"
    checkpoint_every: float = 2.0

    def __post_init__(self) -> None:
        if self.features not in FEATURE_KINDS:
            raise ValueError(f"features must be one of {', '.join(FEATURE_KINDS)}, got {self.features!r}")
        # the weighting's own check (REPS takes no temperature), before any env is built
        make_weighting(self.weighting, temperature=self.temperature, epsilon=ADAPTIVE_EPSILON, credit="episode")
        if self.space is None:
            self.space = "parameter" if "observation" in self.features else "action"
        if self.space not in SPACES:
            raise ValueError(f"space must be one of {', '.join(SPACES)}, got {self.space!r}")
        missing = missing_extra(self.algos)  # snes, pgpe without the [peers] extra: say so before any env is built
        if missing:
            raise ValueError(missing)
        for what in ("trials", "rollouts"):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{what} must be a whole number >= 1, got {value!r}")

    @property
    def algos(self) -> list[str]:
        return [self.algorithm] if isinstance(self.algorithm, str) else list(self.algorithm)

    @classmethod
    def from_run_config(cls, cfg: RunConfig) -> TrainConfig:
        """The settings of a command-line run: ``cfg``'s shared ones and those of its
        ``extra`` that are train's (``features``, ``max_steps``, ``weighting``, ...)."""
        names = {f.name for f in dataclasses.fields(cls)}
        shared = {k: v for k, v in dataclasses.asdict(cfg).items() if k in names}
        return cls(algorithm=list(cfg.algos), **shared, **{k: v for k, v in cfg.extra.items() if k in names})
