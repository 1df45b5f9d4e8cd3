"""PePPER (and every other algorithm of the registry) on any TorchRL env: :func:`train`.

The env is wrapped with the feature transforms (:mod:`torch_pepper.envs.feature_transforms`);
:class:`~torch_pepper.envs.rollouts.EnvEpisodes` plays a search's parameters ``Theta``
(``(*B, H, d, p)``, one matrix per rollout) on it, one pass per env batch, and returns the aligned episodes ``[*B, H, T]`` with the steps after each
episode's end masked (``("next", "done")``); the runner does the rest (iterations,
evaluation of the mean policy, ``results.json``, checkpoints and resume, progress, logging).
"""

from __future__ import annotations

import inspect
import math
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase, SerialEnv, StepCounter, TransformedEnv

from ..envs.feature_transforms import (FEATURE_KINDS, ObservationFeatures, TimeFeatures, feature_transform, find_transform,
                            statistics)
from ..envs.rollouts import EnvEpisodes, EnvSetupError, action_dim, flat_batch, innermost
from ..functional import valid_mask
from ..names import DEFAULT_ALGORITHM, DEFAULT_FEATURES, SPACES, missing_extra
from ..objectives.weighting import make_weighting
from .run import IterationHook, RunConfig, Task, run_task
from ..search.registry import ADAPTIVE_EPSILON
from .storage import atomic_save, locked_folder

__all__ = ["default_init_variance", "train"]

#: The initial exploration's action standard deviation, as a fraction of each action
#: dimension's half range (of 1 for unbounded actions): 0.5, a quarter of the range, as
#: pycma advises for CMA-ES's sigma0 (a quarter of the search domain's width). See
#: :func:`default_init_variance`.
ACTION_SPREAD = 0.5


def _gym_spec(env: EnvBase):
    """The Gymnasium ``EnvSpec`` behind a torchrl Gym wrapper (or its vector env), else None."""
    gym_env = getattr(innermost(env), "_env", None)
    return getattr(gym_env, "spec", None) or getattr(getattr(gym_env, "envs", [None])[0], "spec", None)


def _episode_length(env: EnvBase) -> int | None:
    """The env's own time limit: a ``StepCounter``'s ``max_steps`` in its transforms, or a
    Gymnasium env's ``max_episode_steps``; None if it has neither."""
    counter = find_transform(env, StepCounter)
    if counter is not None and counter.max_steps is not None:
        return int(counter.max_steps)
    steps = getattr(_gym_spec(env), "max_episode_steps", None)
    return int(steps) if steps else None


def _env_name(env: EnvBase) -> str:
    """The Gymnasium id, or the class name of the innermost env."""
    return getattr(_gym_spec(env), "id", None) or type(innermost(env)).__name__


class _EnvState(IterationHook):
    """Checkpoints the episodes' statistics and seeds with the run, and restarts them for
    every algorithm; keeps each algorithm's final mean policy and statistics."""

    def __init__(self, episodes: EnvEpisodes) -> None:
        self.episodes = episodes
        self.policies: dict[str, dict] = {}

    def start(self, algo: str) -> None:
        self.episodes.restart()

    def __call__(self, algo, iteration, search, td) -> None:
        moments = self.episodes.moments
        # copies: the moments are updated in place by the evaluation that follows
        loc, scale = (x.clone() for x in statistics(moments)) if moments is not None else (None, None)
        self.policies[algo] = {"iteration": iteration, "mean": search.mean.detach().cpu().clone(),
                               "loc": loc, "scale": scale, "final_seeds": self.episodes.eval_seeds()}

    def state_dict(self) -> dict:
        return {"episodes": self.episodes.state_dict(), "policies": self.policies}

    def load_state_dict(self, state: dict) -> None:
        self.episodes.load_state_dict(state["episodes"])
        self.policies = state["policies"]


def default_init_variance(phi_square: float, bounds: tuple[Tensor, Tensor] | None) -> float:
    """``s0`` such that the first rollouts' actions spread a quarter of the action range:
    ``s0 |phi|^2 = (ACTION_SPREAD * half range)^2``, the half range's root mean square over
    the action dims (1 for unbounded actions), ``phi_square`` the features' mean ``|phi|^2``.

    >>> default_init_variance(5.0, (torch.tensor([-3.0]), torch.tensor([3.0])))
    0.45
    """
    half = 1.0 if bounds is None else float(((bounds[1] - bounds[0]) / 2).pow(2).mean().sqrt())
    return (ACTION_SPREAD * half) ** 2 / phi_square


def _mean_square_norm(time: TimeFeatures | None, obs: ObservationFeatures | None) -> float:
    """Mean ``|phi|^2`` of the features: the time features' over ``1..T``, one per
    normalised observation dim (unit variance), one for the constant."""
    total = 0.0
    if time is not None:
        phi = time.basis(torch.arange(1, time.max_steps + 1))
        total += float((phi * phi).sum(-1).mean())
    if obs is not None:
        total += obs.num_features
    return total


#: The longest probe episode :func:`train` plays to find the episode length of time features.
PROBE_STEPS = 10_000


def _probe_length(make_env: Callable[..., EnvBase]) -> int:
    """The length of one episode of zero actions on a fresh env (its first row to end), with a
    ``UserWarning`` that says so: the ``T`` of time features for an env that ends every
    episode after a fixed number of steps but declares no time limit. An
    :class:`EnvSetupError` naming ``max_steps`` if it has not ended after :data:`PROBE_STEPS`."""
    import warnings

    env = _make(make_env, 1) if _takes_num_envs(make_env) else _make(make_env)
    try:
        zero = env.action_spec.zero()
        td = env.rollout(PROBE_STEPS, lambda td: td.set("action", zero), break_when_any_done=True)
    finally:
        env.close(raise_if_closed=False)
    if not bool(td.get(("next", "done"))[..., -1, :].any()):  # td [*B, steps]: the last step ended it
        raise EnvSetupError(f"the env has no time limit of its own, and an episode of zero actions did not end "
                            f"within {PROBE_STEPS} steps", "max_steps", "T (the episode length)")
    T = int(td.shape[-1])
    warnings.warn(f"the env declares no time limit; an episode of zero actions ended after {T} steps, so the time "
                  f"features cover T = {T} steps (pass max_steps to choose T)", UserWarning, stacklevel=3)
    return T


def _takes_num_envs(make_env: Callable[..., EnvBase]) -> bool:
    try:
        return "num_envs" in inspect.signature(make_env).parameters
    except (TypeError, ValueError):  # a builtin or C callable: no signature to read
        return False


def _make(make_env: Callable[..., EnvBase], num_envs: int | None = None) -> EnvBase:
    env = make_env() if num_envs is None else make_env(num_envs=num_envs)
    if not isinstance(env, EnvBase):
        raise TypeError("make_env() must return a torchrl EnvBase (e.g. torchrl.envs.GymEnv(...)), "
                        f"got {type(env).__name__}")
    return env


def _build_envs(make_env: Callable[..., EnvBase], trials: int, rollouts: int) -> tuple[EnvBase, EnvBase, EnvBase]:
    """The rollout env, the evaluation env (possibly the same) and the first env made (to read
    the env's name and time limit from): batched as asked where ``make_env`` takes
    ``num_envs``, else as it comes (an unbatched env: ``SerialEnv`` copies)."""
    if _takes_num_envs(make_env):
        env = _make(make_env, trials * rollouts)
        return env, (env if trials == trials * rollouts else _make(make_env, trials)), env
    env = _make(make_env)
    if env.batch_size:
        return env, env, env  # the evaluation pads its rows to the env's batch
    copies = SerialEnv(rollouts, make_env) if rollouts > 1 else env
    evaluation = env if trials == 1 else SerialEnv(trials, make_env)
    return copies, evaluation, env


def train(
    make_env: Callable[..., EnvBase],
    algorithm: str | Sequence[str] = DEFAULT_ALGORITHM,
    features: str = DEFAULT_FEATURES,
    *,
    iterations: int = 100,
    rollouts: int = 20,
    elites: int | None = None,
    trials: int = 1,
    seed: int = 0,
    out: str | Path | None = None,
    max_steps: int | None = None,
    eval_episodes: int = 1,
    common_starts: bool = False,
    num_features: int | None = None,
    observation_keys: Sequence | None = None,
    latent_dim: int | str | None = None,
    init_variance: float | None = None,
    weighting: str = "reps",
    temperature: float | None = None,
    space: str | None = None,
    variance_floor: float = 1e-6,
    estep: str = "new-mean",
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    logger=None,
    checkpoint_every: float = 2.0,
    extra: dict | None = None,
    name: str | None = None,
) -> dict:
    """Learn a policy ``a_t = Theta phi_t`` on the env ``make_env()`` returns.

    Args:
        make_env: returns a torchrl ``EnvBase`` with continuous actions ``(*batch, d)`` (or
            ``(*batch, *shape)``: ``d`` is their count per row, 1 for a Box of shape ``()``):
            unbatched (then ``rollouts`` copies are stepped side by side in a torchrl
            ``SerialEnv``, and ``trials`` copies evaluate the mean policies) or with one batch
            dim of parallel copies (e.g. ``GymEnv(name, num_envs=n)``: rows are played ``n``
            at a time, and the evaluation pads its ``trials`` rows to ``n``). If ``make_env``
            takes a ``num_envs`` keyword, it is asked for ``trials x rollouts`` rows for the
            rollouts (one pass per iteration) and ``trials`` for the evaluation.
        algorithm: a name of :data:`torch_pepper.names.ALGORITHMS`, or several; default
            ``pepper-adaptive``, the recommended one (``torch-pepper gym``'s default too).
        features: ``"observation"`` (the default, as for ``torch-pepper gym``: feedback, a
            linear policy of the normalised state), ``"time"`` (open loop: a movement over
            the episode), ``"time+observation"``.
        iterations, rollouts, trials, seed: as on the command line (``trials`` independent
            learners, batched).
        elites: how many of the best rollouts an update uses; None: each algorithm's own
            default (REPS: all; top-k: half; CMA-ES: pycma's ``popsize // 2``).
        out: folder of ``results.json``, ``checkpoint.pt`` and ``policies.pt`` (each
            algorithm's final mean policies ``(trials, d, p)`` with their observation
            statistics and feature layout: :func:`torch_pepper.load_policy` makes an actor
            of one); None: nothing is kept on disk.
        max_steps: ``T``; default the env's own time limit (a ``StepCounter`` or a Gymnasium
            ``max_episode_steps``), or with time features alone, for an env without one, the
            length of a probe episode of zero actions (with a warning; an env whose probe does
            not end within :data:`PROBE_STEPS` steps is refused). Episodes end at ``T`` or
            earlier, when the env says done.
        eval_episodes: episodes per evaluation of a mean policy; its return and length are
            their means.
        common_starts: common random numbers for envs with random starts: the rollouts of an
            iteration all start from one seed, a new one each iteration, and the evaluation's
            episodes from the same fixed seeds every time (a Gymnasium env under torchrl's
            ``GymWrapper`` only; see :class:`~torch_pepper.envs.rollouts.EnvEpisodes`).
        num_features, observation_keys: of the feature transforms
            (:func:`~torch_pepper.envs.feature_transform`).
        latent_dim: PePPER's ``n``; default ``ceil(d / 2)``.
        init_variance: ``s0`` per parameter; default :func:`default_init_variance` (the
            first actions' standard deviation is a quarter of the action range).
        weighting: ``"reps"`` (default: episode-based REPS, KL bound 1, returns of any sign
            and scale, no setting to choose) or ``"topk"`` (the thesis's: the best rollouts
            by reward-to-go; the rewards must be ``>= 0``, or pass ``temperature=lambda`` for
            the exponential transform ``exp(lambda (r - max r))``). ``pepper-adaptive`` and
            CMA-ES keep their own weighting.
        space: where the EM algorithms fit their exploration: ``"parameter"`` (each rollout's
            ``Theta``; the default with observation features, which differ from rollout to
            rollout) or ``"action"`` (every step's action, the thesis's; the default with time
            features alone, which every rollout shares).
        resume: continue the run in ``out`` (same settings).
        progress, logger, checkpoint_every, device, variance_floor, estep: as on the command line.
        extra: more entries for the run's configuration (``results.json``'s ``"config"``).
        name: ``results.json``'s ``"task"`` (a resume checks it); default the env's name
            (its Gymnasium id, or its class name).

    Returns:
        the ``results.json`` dict: ``{"task", "config", "algorithms": {NAME: {"return_mean":
        [...], "return_std": [...], "length_mean": [...], "final": {...}, ...}}}``, index 0 =
        the initial mean policy.

    Raises:
        EnvSetupError: (a ``ValueError``, :mod:`torch_pepper.envs.rollouts`) the env cannot be
            trained on as given -- Gymnasium cannot make it, its actions are discrete, it has no
            time limit and ``max_steps`` is None, ... -- found before anything is written.
        FolderInUseError: (a ``RuntimeError``, :mod:`torch_pepper.experiment.storage`) another live run
            is writing in ``out``.
    """
    if features not in FEATURE_KINDS:
        raise ValueError(f"features must be one of {', '.join(FEATURE_KINDS)}, got {features!r}")
    # the losses' own checks, before any env is built
    make_weighting(weighting, temperature=temperature, epsilon=ADAPTIVE_EPSILON, credit="episode")
    space = ("parameter" if "observation" in features else "action") if space is None else space
    if space not in SPACES:
        raise ValueError(f"space must be one of {', '.join(SPACES)}, got {space!r}")
    algos = [algorithm] if isinstance(algorithm, str) else list(algorithm)
    missing = missing_extra(algos)  # snes, pgpe without the [peers] extra: say so before any env is built
    if missing:
        raise ValueError(missing)
    for what, value in (("trials", trials), ("rollouts", rollouts)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{what} must be a whole number >= 1, got {value!r}")
    env, eval_base, first = _build_envs(make_env, trials, rollouts)
    try:
        T = max_steps if max_steps is not None else _episode_length(first)
        if T is None and features == "time":
            T = _probe_length(make_env)
        if T is None:
            raise EnvSetupError("the env has no time limit of its own", "max_steps", "T (the episode length)")
        if isinstance(T, bool) or not isinstance(T, int) or T < 1:
            raise ValueError(f"max_steps must be a whole number >= 1, got {T!r}")
        env_name = _env_name(first)
        for e in (env, eval_base):
            flat_batch(e)  # refuses more than one batch dim
        # the passes stop at T themselves: a StepCounter is needed only for the time features
        transform = dict(max_steps=T if "time" in features else None, num_features=num_features,
                         observation_keys=observation_keys)
        rollout_env = TransformedEnv(env, feature_transform(features, **transform), auto_unwrap=False)
        eval_env = rollout_env if eval_base is env else TransformedEnv(
            eval_base, feature_transform(features, **transform), auto_unwrap=False)
        action_spec = rollout_env.action_spec
        if action_spec.dtype is None or not action_spec.dtype.is_floating_point:
            raise EnvSetupError(f"train needs continuous actions; {env_name} has {type(action_spec).__name__} "
                                f"actions of dtype {action_spec.dtype}")
        d = action_dim(rollout_env)
        p = rollout_env.observation_spec["features"].shape[-1]
        episodes = EnvEpisodes(rollout_env, eval_env, max_steps=T, groups=trials, seed=seed,
                               eval_episodes=eval_episodes, common_starts=common_starts)
        obs = episodes.observation["rollout"]
        time = find_transform(rollout_env, TimeFeatures)
        if init_variance is None:
            init_variance = default_init_variance(_mean_square_norm(time, obs), episodes.bounds)
        latent_dim = math.ceil(d / 2) if latent_dim is None else latent_dim
        cfg = RunConfig(
            algos=algos, trials=trials, iterations=iterations, rollouts=rollouts, elites=elites, latent_dim=latent_dim,
            init_variance=init_variance, seed=seed, device=device, variance_floor=variance_floor,
            checkpoint_every=checkpoint_every, estep=estep,
            extra={"env": env_name, "features": features, "max_steps": T, "feature_dim": p, "weighting": weighting,
                   "temperature": temperature, "space": space, "eval_episodes": eval_episodes,
                   "common_starts": common_starts, **(extra or {})},
        )
        if isinstance(cfg.latent_dim, int) and cfg.latent_dim > d:
            raise EnvSetupError(f"latent_dim {cfg.latent_dim} exceeds the env's {d} action dims; give 1 to {d} or "
                                "'auto'")
        hook = _EnvState(episodes)
        task = Task(name=name or env_name, env=episodes, action_dim=d, feature_dim=p, metrics=_metrics,
                    temperature=temperature, on_iteration=hook, dtype=torch.float64, weighting=weighting, space=space)
        with tempfile.TemporaryDirectory(prefix="torch-pepper-") as scratch:
            folder = Path(scratch if out is None else out)
            with locked_folder(folder):  # policies.pt too
                results = run_task(task, cfg, folder, progress=progress, logger=logger, resume=resume)
                if out is not None:
                    layout = dict(features=features, max_steps=T, env=env_name,
                                  num_features=None if time is None else time.num_features,
                                  observation_keys=None if obs is None else list(obs.in_keys),
                                  action_shape=tuple(action_spec.shape[len(env.batch_size):]),
                                  action_dtype=action_spec.dtype, bounds=episodes.bounds)
                    policies = {a: dict(v, **layout) for a, v in hook.policies.items()}
                    atomic_save(lambda path: torch.save(policies, path), folder / "policies.pt")
        return results
    finally:
        for e in {id(x): x for x in (env, eval_base, first)}.values():
            e.close(raise_if_closed=False)


def _metrics(td: TensorDictBase, search) -> dict[str, Tensor]:
    """The mean policy's episode length (steps before the env said done, or ``T``; the mean
    over its evaluation episodes ``[*B, N, T]``)."""
    return {"length": valid_mask(td.get(("next", "done")).squeeze(-1)).sum(-1).to(torch.float64).mean(-1)}
