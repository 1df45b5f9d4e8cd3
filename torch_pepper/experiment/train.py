"""PePPER (and every other algorithm of the registry) on any TorchRL env: :func:`train`.

The env is wrapped with the feature transforms (:mod:`torch_pepper.envs.feature_transforms`);
:class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes` plays a search's parameters ``Theta``
(``(*B, H, d, p)``, one matrix per rollout) on it, one pass per env batch, and returns the
aligned episodes ``[*B, H, T]`` with the steps after each episode's end masked
(``("next", "done")``); the runner does the rest (iterations, evaluation of the mean policy,
``results.json``, checkpoints and resume, progress, logging).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from ..envs.errors import EnvSetupError
from ..envs.feature_transforms import statistics
from ..rollouts.env_episodes import EnvEpisodes
from ..rollouts.setup import EnvSetup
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
        EnvSetupError: (a ``ValueError``, :mod:`torch_pepper.envs.errors`) the env cannot be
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
    c = config
    with EnvSetup(make_env, features=c.features, trials=c.trials, rollouts=c.rollouts, seed=c.seed,
                  max_steps=c.max_steps, eval_episodes=c.eval_episodes, common_starts=c.common_starts,
                  num_features=c.num_features, observation_keys=c.observation_keys, workers=workers,
                  cluster=cluster) as envs:
        cfg = _run_config(envs, c, extra)
        task = Task(name=name or envs.name, env=envs.episodes, action_dim=envs.action_dim,
                    feature_dim=envs.feature_dim, metrics=_metrics, on_iteration=_EnvState(envs.episodes),
                    dtype=torch.float64)
        with tempfile.TemporaryDirectory(prefix="torch-pepper-") as scratch:
            folder = Path(scratch if out is None else out)
            with locked_folder(folder):  # policies.pt too
                results = run_task(task, cfg, folder, progress=progress, logger=logger, resume=resume)
                if out is not None:
                    layout = envs.layout
                    policies = {a: dict(v, **layout) for a, v in task.on_iteration.policies.items()}
                    atomic_save(lambda path: torch.save(policies, path), folder / "policies.pt")
        return results


def _run_config(envs: EnvSetup, c: TrainConfig, extra: dict | None) -> RunConfig:
    """The run's configuration: ``c`` with what is derived from the envs (``T``, ``p``, and by
    default ``latent_dim = ceil(d / 2)`` and the initial variance)."""
    d = envs.action_dim
    latent_dim = math.ceil(d / 2) if c.latent_dim is None else c.latent_dim
    if isinstance(latent_dim, int) and latent_dim > d:
        raise EnvSetupError(f"latent_dim {latent_dim} exceeds the env's {d} action dims; give 1 to {d} or 'auto'")
    return RunConfig(
        algos=c.algos, trials=c.trials, iterations=c.iterations, rollouts=c.rollouts, elites=c.elites,
        latent_dim=latent_dim, init_variance=envs.default_init_variance() if c.init_variance is None else c.init_variance,
        seed=c.seed, device=c.device, variance_floor=c.variance_floor, checkpoint_every=c.checkpoint_every,
        estep=c.estep, weighting=c.weighting, temperature=c.temperature, space=c.space,
        extra={"env": envs.name, "features": c.features, "max_steps": envs.T, "feature_dim": envs.feature_dim,
               "eval_episodes": c.eval_episodes, "common_starts": c.common_starts, **(extra or {})},
    )


def _metrics(td: TensorDictBase, search) -> dict[str, Tensor]:
    """The mean policy's episode length (steps before the env said done, or ``T``; the mean
    over its evaluation episodes ``[*B, N, T]``)."""
    return {"length": valid_mask(td.get(("next", "done")).squeeze(-1)).sum(-1).to(torch.float64).mean(-1)}
