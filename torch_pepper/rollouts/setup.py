"""The envs of :func:`torch_pepper.train`, built from the user's ``make_env``, and what is read
off them before a run: the episode length (the env's own time limit, or a probe episode's),
the env's name, and the initial exploration that fits its action range; and the players of
its worker pools (:class:`FeaturedEnvPlayers`)."""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor
from torchrl.envs import EnvBase, SerialEnv, StepCounter

from ..envs.feature_transforms import ObservationFeatures, TimeFeatures, find_transform, with_features
from .passes import EnvSetupError, PassPlayer, innermost

__all__ = ["ACTION_SPREAD", "PROBE_STEPS", "FeaturedEnvPlayers", "build_envs", "default_init_variance", "env_name", "episode_length",
           "make_checked", "mean_square_norm", "probe_length", "takes_num_envs"]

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


def probe_length(make_env: Callable[..., EnvBase]) -> int:
    """The length of one episode of zero actions on a fresh env (its first row to end), with a
    ``UserWarning`` that says so: the ``T`` of time features for an env that ends every
    episode after a fixed number of steps but declares no time limit. An
    :class:`EnvSetupError` naming ``max_steps`` if it has not ended after :data:`PROBE_STEPS`."""
    env = make_checked(make_env, 1) if takes_num_envs(make_env) else make_checked(make_env)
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


def build_envs(make_env: Callable[..., EnvBase], trials: int, rollouts: int) -> tuple[EnvBase, EnvBase, EnvBase]:
    """The rollout env, the evaluation env (possibly the same) and the first env made (to read
    the env's name and time limit from): batched as asked where ``make_env`` takes
    ``num_envs``, else as it comes (an unbatched env: ``SerialEnv`` copies)."""
    if takes_num_envs(make_env):
        env = make_checked(make_env, trials * rollouts)
        return env, (env if trials == trials * rollouts else make_checked(make_env, trials)), env
    env = make_checked(make_env)
    if env.batch_size:
        return env, env, env  # the evaluation pads its rows to the env's batch
    copies = SerialEnv(rollouts, make_env) if rollouts > 1 else env
    evaluation = env if trials == 1 else SerialEnv(trials, make_env)
    return copies, evaluation, env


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
