"""PePPER (and every other algorithm of the registry) on any TorchRL env: :func:`train`.

The env is wrapped with the feature transforms (:mod:`torch_pepper.envs.feature_transforms`);
:class:`~torch_pepper.envs.env_episodes.EnvEpisodes` plays a search's parameters ``Theta``
(``(*B, H, d, p)``, one matrix per rollout) on it, one pass per env batch, and returns the
aligned episodes ``[*B, H, T]`` with the steps after each episode's end masked
(``("next", "done")``); the runner does the rest (iterations, evaluation of the mean policy,
``results.json``, checkpoints and resume, progress, logging).
"""

from __future__ import annotations

import math
import pickle
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from ..envs.building import (
    FeaturedEnvPlayers,
    make_checked,
    takes_num_envs,
    build_envs,
    default_init_variance,
    env_name,
    episode_length,
    mean_square_norm,
    probe_length,
)
from ..envs.feature_transforms import TimeFeatures, find_transform, statistics, with_features
from ..envs.env_episodes import EnvEpisodes
from ..envs.rollouts import EnvSetupError, action_dim, flat_batch
from ..functional import valid_mask
from .config import RunConfig
from .run import run_task
from .storage import atomic_save, locked_folder
from .task import IterationHook, Task
from .train_config import TrainConfig

__all__ = ["TrainConfig", "train"]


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


def train(
    make_env: Callable[..., EnvBase],
    algorithm: str | Sequence[str] | None = None,
    features: str | None = None,
    *,
    config: TrainConfig | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    logger=None,
    extra: dict | None = None,
    name: str | None = None,
    workers: int = 1,
    cluster: str | None = None,
    **settings,
) -> dict:
    """Learn a policy ``a_t = Theta phi_t`` on the env ``make_env()`` returns.

    The settings are a :class:`TrainConfig`, given whole (``config=``) or as its keywords
    (``train(make_env, "pepper", "time", iterations=50, rollouts=20)``), not both.

    Args:
        make_env: returns a torchrl ``EnvBase`` with continuous actions ``(*batch, d)`` (or
            ``(*batch, *shape)``: ``d`` is their count per row, 1 for a Box of shape ``()``):
            unbatched (then ``rollouts`` copies are stepped side by side in a torchrl
            ``SerialEnv``, and ``trials`` copies evaluate the mean policies) or with one batch
            dim of parallel copies (e.g. ``GymEnv(name, num_envs=n)``: rows are played ``n``
            at a time, and the evaluation pads its ``trials`` rows to ``n``). If ``make_env``
            takes a ``num_envs`` keyword, it is asked for ``trials x rollouts`` rows for the
            rollouts (one pass per iteration) and ``trials`` for the evaluation.
        algorithm, features: :class:`TrainConfig`'s, positionally.
        out: folder of ``results.json``, ``checkpoint.pt`` and ``policies.pt`` (each
            algorithm's final mean policies ``(trials, d, p)`` with their observation
            statistics and feature layout: :func:`torch_pepper.load_policy` makes an actor
            of one); None: nothing is kept on disk.
        resume: continue the run in ``out`` (same settings).
        progress, logger: as on the command line.
        extra: more entries for the run's configuration (``results.json``'s ``"config"``).
        name: ``results.json``'s ``"task"`` (a resume checks it); default the env's name
            (its Gymnasium id, or its class name).
        workers: ``> 1``: the rollouts of every iteration are played in that many worker
            processes, each keeping ``make_env(num_envs=m)`` for its ``m = ceil(trials x
            rollouts / workers)`` rows between iterations (``make_env`` must take ``num_envs``
            and be picklable: a module-level function, a ``functools.partial``,
            :class:`~torch_pepper.envs.GymFactory`). The results equal one process's for an
            env that seeds its row ``i`` with the seed plus ``i`` (a Gymnasium vector env).
            The evaluations of the mean policies stay in this process.
        cluster: ``"ray"``, ``"auto"`` or ``"ray://HOST:PORT"``: the same workers as Ray
            actors of that cluster (``workers`` of them, default 1 per CPU of the cluster),
            with the same results; a dead actor's rows are played again by a fresh one, with
            a warning. Neither is part of the run's configuration: a run started locally
            resumes on a cluster and back.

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
    positional = {k: v for k, v in (("algorithm", algorithm), ("features", features)) if v is not None}
    if config is None:
        config = TrainConfig(**positional, **settings)
    elif positional or settings:
        raise ValueError(f"train takes its settings as config= or as keywords, not both: drop "
                         f"{', '.join([*positional, *settings])} or put them into the TrainConfig")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a whole number >= 1, got {workers!r}")
    spread = cluster is not None or workers > 1
    if spread:
        _check_spread(make_env, cluster)
        env, eval_base = None, make_checked(make_env, config.trials)  # the rollouts' envs live in the workers
        first = eval_base
    else:
        env, eval_base, first = build_envs(make_env, config.trials, config.rollouts)
    pool = None
    try:
        spread_over = (lambda players: _pool(players, workers, cluster)) if spread else None
        task, cfg, layout, pool = _env_task(make_env, env, eval_base, first, config, name, extra, spread_over)
        with tempfile.TemporaryDirectory(prefix="torch-pepper-") as scratch:
            folder = Path(scratch if out is None else out)
            with locked_folder(folder):  # policies.pt too
                results = run_task(task, cfg, folder, progress=progress, logger=logger, resume=resume)
                if out is not None:
                    policies = {a: dict(v, **layout) for a, v in task.on_iteration.policies.items()}
                    atomic_save(lambda path: torch.save(policies, path), folder / "policies.pt")
        return results
    finally:
        if pool is not None:
            pool.close()
        for e in {id(x): x for x in (env, eval_base, first) if x is not None}.values():
            e.close(raise_if_closed=False)


def _check_spread(make_env: Callable[..., EnvBase], cluster: str | None) -> None:
    """Refuse what the workers cannot build, before any env is."""
    if cluster is not None:
        from ..cluster import check_cluster

        check_cluster(cluster)
    if not takes_num_envs(make_env):
        raise ValueError("train(workers > 1 or cluster=...) builds make_env(num_envs=m) in each worker: give a "
                         "make_env that takes num_envs (e.g. torch_pepper.envs.GymFactory(env_id)), or workers=1")
    if cluster is None:  # Ray ships make_env with cloudpickle, which takes lambdas too
        try:
            pickle.dumps(make_env)
        except Exception as exc:
            raise ValueError(f"train(workers > 1) sends make_env to worker processes, and it does not pickle "
                             f"({type(exc).__name__}: {exc}): give a module-level function, a functools.partial "
                             "of one, or torch_pepper.envs.GymFactory(env_id), not a lambda or a local "
                             "function") from None


def _pool(players: FeaturedEnvPlayers, workers: int, cluster: str | None):
    """The workers that play the rollouts: local processes, or Ray actors of ``cluster``."""
    from ..envs.player_pool import PlayerPool
    from ..envs.ray_player_pool import RayPlayerPool

    if cluster is None:
        return PlayerPool(workers, players, label="train")
    return RayPlayerPool(cluster, None if workers == 1 else workers, players, label="train")


def _episode_steps(make_env: Callable[..., EnvBase], first: EnvBase, config: TrainConfig) -> int:
    """``T``: ``max_steps``, the env's own time limit, or (time features alone) a probe's."""
    T = config.max_steps if config.max_steps is not None else episode_length(first)
    if T is None and config.features == "time":
        T = probe_length(make_env)
    if T is None:
        raise EnvSetupError("the env has no time limit of its own", "max_steps", "T (the episode length)")
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise ValueError(f"max_steps must be a whole number >= 1, got {T!r}")
    return T


def _env_task(make_env, env: EnvBase | None, eval_base: EnvBase, first: EnvBase, config: TrainConfig,
              name: str | None, extra: dict | None, spread_over: Callable | None = None) -> tuple[Task, RunConfig, dict, Any]:
    """The task of the envs, the run's configuration, the feature layout that ``policies.pt``
    records beside each mean policy, and the pool of workers that play the rollouts
    (``env`` None: ``spread_over(build)`` makes it from the builder of their players; else None)."""
    c = config
    T, label = _episode_steps(make_env, first, c), env_name(first)
    for e in (env, eval_base):
        if e is not None:
            flat_batch(e)  # refuses more than one batch dim
    # the passes stop at T themselves: a StepCounter is needed only for the time features
    transform = dict(max_steps=T if "time" in c.features else None, num_features=c.num_features,
                     observation_keys=c.observation_keys)
    eval_env = with_features(eval_base, c.features, **transform)
    rollout_env = eval_env if env is eval_base else None if env is None else with_features(env, c.features, **transform)
    action_spec = eval_env.action_spec
    if action_spec.dtype is None or not action_spec.dtype.is_floating_point:
        raise EnvSetupError(f"train needs continuous actions; {label} has {type(action_spec).__name__} "
                            f"actions of dtype {action_spec.dtype}")
    d, p = action_dim(eval_env), eval_env.observation_spec["features"].shape[-1]
    pool = None if env is not None else spread_over(FeaturedEnvPlayers(make_env, c.features, transform, T, c.common_starts))
    episodes = EnvEpisodes(rollout_env, eval_env, max_steps=T, groups=c.trials, seed=c.seed,
                           eval_episodes=c.eval_episodes, common_starts=c.common_starts, pool=pool)
    obs, time = episodes.observation["rollout"], find_transform(eval_env, TimeFeatures)
    init_variance = c.init_variance
    if init_variance is None:
        init_variance = default_init_variance(mean_square_norm(time, obs), episodes.bounds)
    cfg = RunConfig(
        algos=c.algos, trials=c.trials, iterations=c.iterations, rollouts=c.rollouts, elites=c.elites,
        latent_dim=math.ceil(d / 2) if c.latent_dim is None else c.latent_dim, init_variance=init_variance,
        seed=c.seed, device=c.device, variance_floor=c.variance_floor, checkpoint_every=c.checkpoint_every,
        estep=c.estep, extra={"env": label, "features": c.features, "max_steps": T, "feature_dim": p,
                              "weighting": c.weighting, "temperature": c.temperature, "space": c.space,
                              "eval_episodes": c.eval_episodes, "common_starts": c.common_starts, **(extra or {})},
    )
    if isinstance(cfg.latent_dim, int) and cfg.latent_dim > d:
        raise EnvSetupError(f"latent_dim {cfg.latent_dim} exceeds the env's {d} action dims; give 1 to {d} or 'auto'")
    task = Task(name=name or label, env=episodes, action_dim=d, feature_dim=p, metrics=_metrics,
                temperature=c.temperature, on_iteration=_EnvState(episodes), dtype=torch.float64,
                weighting=c.weighting, space=c.space)
    # the id a later process can build (a GymFactory's "module:ID" imports its module first)
    buildable = getattr(make_env, "env_id", label)
    layout = dict(features=c.features, max_steps=T, env=buildable,
                  num_features=None if time is None else time.num_features,
                  observation_keys=None if obs is None else list(obs.in_keys),
                  action_shape=tuple(action_spec.shape[len(eval_base.batch_size):]), action_dtype=action_spec.dtype,
                  bounds=episodes.bounds)
    return task, cfg, layout, pool


def _metrics(td: TensorDictBase, search) -> dict[str, Tensor]:
    """The mean policy's episode length (steps before the env said done, or ``T``; the mean
    over its evaluation episodes ``[*B, N, T]``)."""
    return {"length": valid_mask(td.get(("next", "done")).squeeze(-1)).sum(-1).to(torch.float64).mean(-1)}
