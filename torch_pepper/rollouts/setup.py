"""The envs of a user's ``make_env``, set up once for a run (:class:`EnvSetup`): built (here,
or in a pool of workers' players, :class:`FeaturedEnvPlayers`), with what is read off them
before a run: the episode length (the env's own time limit, or a probe episode's), the env's
name, its layout and the initial exploration that fits its action range."""

from __future__ import annotations

import inspect
import pickle
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor
from torchrl.envs import EnvBase, SerialEnv, StepCounter

from ..envs.feature_transforms import ObservationFeatures, TimeFeatures, find_transform, with_features
from .env_episodes import EnvEpisodes
from ..envs.errors import EnvSetupError
from .passes import PassPlayer, action_dim, flat_batch, innermost

__all__ = ["ACTION_SPREAD", "PROBE_STEPS", "EnvSetup", "FeaturedEnvPlayers", "default_init_variance", "env_name",
           "episode_length", "make_checked", "mean_square_norm", "probe_length", "takes_num_envs"]

#: The initial exploration's action standard deviation, as a fraction of each action
#: dimension's half range (of 1 for unbounded actions): 0.5, a quarter of the range, as
#: pycma advises for CMA-ES's sigma0 (a quarter of the search domain's width). See
#: :func:`default_init_variance`.
ACTION_SPREAD = 0.5


def _gym_spec(env: EnvBase):
    """The Gymnasium ``EnvSpec`` behind a torchrl Gym wrapper (or its vector env), else None."""
    gym_env = getattr(innermost(env), "_env", None)
    return getattr(gym_env, "spec", None) or getattr(getattr(gym_env, "envs", [None])[0], "spec", None)


def episode_length(env: EnvBase) -> int | None:
    """The env's own time limit: a ``StepCounter``'s ``max_steps`` in its transforms, or a
    Gymnasium env's ``max_episode_steps``; None if it has neither."""
    counter = find_transform(env, StepCounter)
    if counter is not None and counter.max_steps is not None:
        return int(counter.max_steps)
    steps = getattr(_gym_spec(env), "max_episode_steps", None)
    return int(steps) if steps else None


def env_name(env: EnvBase) -> str:
    """The Gymnasium id, or the class name of the innermost env."""
    return getattr(_gym_spec(env), "id", None) or type(innermost(env)).__name__


def default_init_variance(phi_square: float, bounds: tuple[Tensor, Tensor] | None) -> float:
    """``s0`` such that the first rollouts' actions spread a quarter of the action range:
    ``s0 |phi|^2 = (ACTION_SPREAD * half range)^2``, the half range's root mean square over
    the action dims (1 for unbounded actions), ``phi_square`` the features' mean ``|phi|^2``.

    >>> default_init_variance(5.0, (torch.tensor([-3.0]), torch.tensor([3.0])))
    0.45
    """
    half = 1.0 if bounds is None else float(((bounds[1] - bounds[0]) / 2).pow(2).mean().sqrt())
    return (ACTION_SPREAD * half) ** 2 / phi_square


def mean_square_norm(time: TimeFeatures | None, obs: ObservationFeatures | None) -> float:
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


def probe_length(make_env: Callable[..., EnvBase], batched: bool) -> int:
    """The length of one episode of zero actions on a fresh env (its first row to end), with a
    ``UserWarning`` that says so: the ``T`` of time features for an env that ends every
    episode after a fixed number of steps but declares no time limit. An
    :class:`EnvSetupError` naming ``max_steps`` if it has not ended after :data:`PROBE_STEPS`."""
    env = make_checked(make_env, 1 if batched else None)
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


def takes_num_envs(make_env: Callable[..., EnvBase]) -> bool:
    """Whether ``make_env`` takes a ``num_envs`` keyword (it then builds batched copies)."""
    try:
        return "num_envs" in inspect.signature(make_env).parameters
    except (TypeError, ValueError):  # a builtin or C callable: no signature to read
        return False


def make_checked(make_env: Callable[..., EnvBase], num_envs: int | None = None) -> EnvBase:
    """``make_env()`` (or ``make_env(num_envs=n)``), refused with a ``TypeError`` unless a torchrl ``EnvBase``."""
    env = make_env() if num_envs is None else make_env(num_envs=num_envs)
    if not isinstance(env, EnvBase):
        raise TypeError("make_env() must return a torchrl EnvBase (e.g. torchrl.envs.GymEnv(...)), "
                        f"got {type(env).__name__}")
    return env


@dataclass
class FeaturedEnvPlayers:
    """``build(m)`` of a worker pool (:mod:`torch_pepper.pools.players`): a
    :class:`PassPlayer` of ``make_env(num_envs=m)`` under the feature transform
    ``feature_transform(features, **transform)`` (:func:`with_features`); picklable where ``make_env`` is.
    """

    make_env: Callable[..., EnvBase]
    features: str
    transform: dict
    max_steps: int
    common_starts: bool = False
    dtype: torch.dtype = torch.float64

    def __call__(self, m: int) -> PassPlayer:
        featured = with_features(make_checked(self.make_env, m), self.features, **self.transform)
        return PassPlayer(featured, max_steps=self.max_steps, dtype=self.dtype, common_starts=self.common_starts)


class EnvSetup:
    """The envs of ``make_env`` for a run, built once: the rollouts' player (here, or a pool of
    worker processes or Ray actors), the evaluation env, ``T`` and the feature layout.

    Args:
        make_env: returns a torchrl ``EnvBase`` with continuous actions; unbatched (then
            ``rollouts`` copies in a ``SerialEnv``, ``trials`` for the evaluation), with one
            batch dim, or taking ``num_envs`` (``trials x rollouts`` rows, ``trials`` for the
            evaluation).
        features, num_features, observation_keys: of the feature transform
            (:func:`~torch_pepper.envs.feature_transform`).
        trials, rollouts, seed, eval_episodes, common_starts: of the episodes
            (:class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes`).
        max_steps: ``T``; None: the env's own time limit or, for time features alone, a probe
            episode's length.
        workers, cluster: ``workers > 1`` or a cluster address: the rollouts are played by a
            :class:`~torch_pepper.pools.players.PlayerPool` (or a Ray
            :class:`~torch_pepper.pools.ray_players.RayPlayerPool`) of ``make_env(num_envs=m)``.

    Attributes:
        episodes: the :class:`EnvEpisodes` of the run (the task's episode source).
        T, name, action_dim, feature_dim: what the run reads off the envs.

    Raises:
        EnvSetupError: the env cannot be trained on as given, found before a run writes anything.

    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(self, make_env: Callable[..., EnvBase], *, features: str, trials: int, rollouts: int, seed: int,
                 max_steps: int | None = None, eval_episodes: int = 1, common_starts: bool = False,
                 num_features: int | None = None, observation_keys=None, workers: int = 1,
                 cluster: str | None = None) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a whole number >= 1, got {workers!r}")
        self.features, self.pool = features, None
        batched = takes_num_envs(make_env)
        spread = cluster is not None or workers > 1
        if spread:
            _check_spread(make_env, cluster, batched)
            eval_base = make_checked(make_env, trials)  # the rollouts' envs live in the workers
            self._made: tuple = (None, eval_base, eval_base)
        else:
            self._made = _build(make_env, batched, trials, rollouts)
        try:
            self._wire(make_env, batched, *self._made, features, max_steps, num_features, observation_keys)
            if spread:
                players = FeaturedEnvPlayers(make_env, features, self.transform, self.T, common_starts)
                self.pool = _pool(players, workers, cluster)
            self.episodes = EnvEpisodes(self._rollout_env, self.eval_env, max_steps=self.T, groups=trials, seed=seed,
                                        eval_episodes=eval_episodes, common_starts=common_starts, pool=self.pool)
        except BaseException:
            self.close()
            raise

    def _wire(self, make_env, batched: bool, env: EnvBase | None, eval_base: EnvBase, first: EnvBase, features: str,
              max_steps: int | None, num_features, observation_keys) -> None:
        """``T``, the name, the featured envs and their ``d``, ``p``, checked (``first``: the
        first env made, which the name and time limit are read from)."""
        T = max_steps if max_steps is not None else episode_length(first)
        if T is None and features == "time":
            T = probe_length(make_env, batched)
        if T is None:
            raise EnvSetupError("the env has no time limit of its own", "max_steps", "T (the episode length)")
        if isinstance(T, bool) or not isinstance(T, int) or T < 1:
            raise ValueError(f"max_steps must be a whole number >= 1, got {T!r}")
        self.T, self.name = T, env_name(first)
        # the id a later process can build (a GymFactory's "module:ID" imports its module first)
        self._buildable = getattr(make_env, "env_id", self.name)
        for e in (env, eval_base):
            if e is not None:
                flat_batch(e)  # refuses more than one batch dim
        # the passes stop at T themselves: a StepCounter is needed only for the time features
        self.transform = dict(max_steps=T if "time" in features else None, num_features=num_features,
                              observation_keys=observation_keys)
        self.eval_env = with_features(eval_base, features, **self.transform)
        self._rollout_env = (self.eval_env if env is eval_base else
                             None if env is None else with_features(env, features, **self.transform))
        spec = self.eval_env.action_spec
        if spec.dtype is None or not spec.dtype.is_floating_point:
            raise EnvSetupError(f"train needs continuous actions; {self.name} has {type(spec).__name__} "
                                f"actions of dtype {spec.dtype}")
        self.action_shape = tuple(spec.shape[len(eval_base.batch_size):])
        self.action_dim = action_dim(self.eval_env)
        self.feature_dim = self.eval_env.observation_spec["features"].shape[-1]
        self._time = find_transform(self.eval_env, TimeFeatures)

    def default_init_variance(self) -> float:
        """:func:`default_init_variance` of these features and action bounds."""
        return default_init_variance(mean_square_norm(self._time, self.episodes.observation["rollout"]),
                                     self.episodes.bounds)

    @property
    def layout(self) -> dict:
        """What ``policies.pt`` records beside each mean policy to rebuild its features."""
        time, obs = self._time, self.episodes.observation["rollout"]
        return dict(features=self.features, max_steps=self.T, env=self._buildable,
                    num_features=None if time is None else time.num_features,
                    observation_keys=None if obs is None else list(obs.in_keys), action_shape=self.action_shape,
                    action_dtype=self.eval_env.action_spec.dtype, bounds=self.episodes.bounds)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        for e in {id(x): x for x in self._made if x is not None}.values():
            e.close(raise_if_closed=False)

    def __enter__(self) -> EnvSetup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _build(make_env: Callable[..., EnvBase], batched: bool, trials: int, rollouts: int
           ) -> tuple[EnvBase, EnvBase, EnvBase]:
    """The rollout env, the evaluation env (possibly the same) and the first env made: batched
    as asked where ``make_env`` takes ``num_envs``, else as it comes (an unbatched env:
    ``SerialEnv`` copies)."""
    if batched:
        env = make_checked(make_env, trials * rollouts)
        return env, (env if trials == trials * rollouts else make_checked(make_env, trials)), env
    env = make_checked(make_env)
    if env.batch_size:
        return env, env, env  # the evaluation pads its rows to the env's batch
    copies = SerialEnv(rollouts, make_env) if rollouts > 1 else env
    evaluation = env if trials == 1 else SerialEnv(trials, make_env)
    return copies, evaluation, env


def _check_spread(make_env: Callable[..., EnvBase], cluster: str | None, batched: bool) -> None:
    """Refuse what the workers cannot build, before any env is."""
    if cluster is not None:
        from ..cluster import check_cluster

        check_cluster(cluster)
    if not batched:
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
    from ..pools.players import PlayerPool
    from ..pools.ray_players import RayPlayerPool

    if cluster is None:
        return PlayerPool(workers, players, label="train")
    return RayPlayerPool(cluster, None if workers == 1 else workers, players, label="train")
