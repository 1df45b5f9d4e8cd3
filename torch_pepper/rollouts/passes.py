"""Playing one parameter matrix per rollout on a torchrl env, one pass of its rows at a time:
:class:`Pass`, :class:`PassPlayer` (the step loop; the workers' players are
:class:`~torch_pepper.rollouts.setup.FeaturedEnvPlayers`), and what they read off an env
(:func:`action_dim`, :func:`flat_batch`, the action bounds; what they cannot use is an
:class:`~torch_pepper.envs.errors.EnvSetupError`). :class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes`
splits a search's rollouts into passes."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded
from torchrl.envs import EnvBase, TransformedEnv

from ..envs.errors import EnvSetupError
from ..envs.feature_transforms import ObservationFeatures, find_transform
from .gym_steps import direct_steps

__all__ = ["Pass", "PassPlayer", "action_dim", "flat_batch", "innermost"]


def innermost(env: EnvBase) -> EnvBase:
    """The env under ``env``'s ``TransformedEnv`` layers."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _row_seeder(env: EnvBase):
    """``seed_rows(seeds)`` that seeds each row of ``env`` with its own seed (a list of one per
    row): Gymnasium's env (vector or single) under torchrl's ``GymWrapper``; else an
    :class:`EnvSetupError`. The next reset of each row then draws from its seeded generator."""
    import gymnasium as gym

    inner = getattr(innermost(env), "_env", None)
    if isinstance(inner, gym.vector.VectorEnv):
        return lambda seeds: inner.reset(seed=list(seeds))
    if isinstance(inner, gym.Env):
        return lambda seeds: inner.reset(seed=seeds[0])
    raise EnvSetupError(f"common starts seed every row of the env alone, which needs a Gymnasium env under torchrl's "
                        f"GymWrapper (e.g. GymFactory(env_id)); got {type(innermost(env)).__name__}")


def flat_batch(env: EnvBase) -> int:
    if len(env.batch_size) > 1:
        raise EnvSetupError(f"make_env() returned an env with batch size {tuple(env.batch_size)}; train takes an "
                            "unbatched env or one batch dim of parallel copies, e.g. GymEnv(..., num_envs=n)")
    return env.batch_size.numel()


def action_dim(env: EnvBase) -> int:
    """``d``: the action entries of one row of ``env``, read past its batch dims (the single
    env's action space: a Box of shape ``()`` has 1, a vector env's copies are not actions).

    >>> from torchrl.envs import PendulumEnv, SerialEnv
    >>> action_dim(PendulumEnv()), action_dim(SerialEnv(3, PendulumEnv))
    (1, 1)
    """
    return env.action_spec.shape[len(env.batch_size):].numel()


def _action_bounds(env: EnvBase, dtype: torch.dtype) -> tuple[Tensor, Tensor] | None:
    spec = env.action_spec
    if isinstance(spec, Bounded):
        d = action_dim(env)
        low, high = spec.space.low.reshape(-1, d)[0].to(dtype), spec.space.high.reshape(-1, d)[0].to(dtype)
        if torch.isfinite(low).all() and torch.isfinite(high).all():
            return low, high
    return None


def _reset_every_row(env: EnvBase) -> TensorDict:
    """A reset request for every row of ``env``: ``"_reset"``, True, of the done flags' shape.

    A plain ``env.reset()`` of torchrl's wrapper of a Gymnasium vector env resets as the last
    step's done flags say: after a pass that stopped with some rows done, it hands back that
    step's observations (the pass before's) while Gymnasium has reset every copy, so the first
    features of a pass would depend on the pass before, which no checkpoint holds. (Before its
    first step the wrapper refuses the request: a fresh env takes a plain reset.)
    """
    done = env.full_done_spec["done"]
    return TensorDict({"_reset": torch.ones(done.shape, dtype=torch.bool, device=done.device)},
                      batch_size=env.batch_size, device=env.device)


@dataclass
class Pass:
    """One pass of ``n`` rows of a featured env (what :class:`PassPlayer` plays).

    Attributes:
        theta: ``(n, d, p)``, each row's parameters.
        loc, scale: ``(n, o)``, each row's observation statistics (None: no observation features).
        real: the first ``real`` rows are real; the pass stops once each of them has ended
            (the others pad a partial pass).
        seeds: each row's seed, used with common starts.
        env_seed: the env's seed for the pass (a Gymnasium vector env seeds its copy ``i``
            with ``env_seed + i``).
    """

    theta: Tensor
    loc: Tensor | None
    scale: Tensor | None
    real: int
    seeds: list[int]
    env_seed: int


class PassPlayer:
    """Plays :class:`Pass` es on one featured env of batch ``()`` or ``(n,)``, ``a_t = Theta phi_t``:
    ``player(pass) -> TensorDict [n, T]`` (the keys of
    :class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes`, without the theta key).

    Args:
        env: the featured env (``"features"`` in every step).
        max_steps: ``T``.
        dtype: of the features, actions and rewards it returns.
        common_starts: seed each row alone with its ``Pass.seeds`` entry (see :class:`EnvEpisodes`).
    """

    def __init__(self, env: EnvBase, *, max_steps: int, dtype: torch.dtype = torch.float64,
                 common_starts: bool = False) -> None:
        self.env, self.max_steps, self.dtype = env, int(max_steps), dtype
        env.observation_spec  # builds the transforms' specs: ObservationFeatures learns its dims there
        self.observation = find_transform(env, ObservationFeatures)
        self.bounds = _action_bounds(env, dtype)
        self.seed_rows = _row_seeder(env) if common_starts else None
        self.stepped = False
        self.direct = direct_steps(env, self.max_steps)  # Gymnasium's vector env stepped past torchrl's wrapper

    def __call__(self, job: Pass) -> TensorDictBase:
        env, theta, obs = self.env, job.theta, self.observation
        n, T = theta.shape[0], self.max_steps
        if obs is not None and job.loc is not None:
            shape = (*env.batch_size, obs.obs_dim)
            obs.set_statistics(job.loc.reshape(shape), job.scale.reshape(shape))
        if self.seed_rows is not None:
            self.seed_rows(job.seeds)
        else:
            try:
                env.set_seed(job.env_seed)
            except NotImplementedError:  # an env without seeding: its own randomness decides
                pass
        td = env.reset(_reset_every_row(env) if self.stepped else None)
        if self.direct is not None:
            buffers = self.direct.play(td, lambda phi: self._actions(theta, phi), job.real, T)
            trailing = self.direct.trailing
        else:
            buffers, trailing = self._torchrl_steps(td, theta, job.real)
        out = TensorDict({key: buf.reshape(n, T, *trailing[key]) for key, buf in buffers.items()}, batch_size=[n, T])
        # done from each row's first end on: the env's later episodes in a row, and the padding
        done = out.get(("next", "done"))
        out.set(("next", "done"), done.to(torch.long).cumsum(1) > 0)
        phi = out.get("features").to(self.dtype)
        out.set("features", phi)
        out.set("action", (theta.unsqueeze(1) @ phi.unsqueeze(-1)).squeeze(-1))  # Theta phi, unclipped
        out.set(("next", "reward"), out.get(("next", "reward")).to(self.dtype))
        return out

    def _actions(self, theta: Tensor, phi: Tensor) -> Tensor:
        """``Theta phi`` ``(n, d)`` of features ``phi`` ``(n, p)`` (in the player's dtype),
        clipped to the env's action bounds."""
        a = (theta @ phi.to(self.dtype).unsqueeze(-1)).squeeze(-1)
        if self.bounds is not None:
            a = torch.minimum(torch.maximum(a, self.bounds[0]), self.bounds[1])
        return a

    def _torchrl_steps(self, td: TensorDictBase, theta: Tensor, real: int) -> tuple[dict, dict]:
        """torchrl's step loop from the reset ``td``: ``{key: (n, T, m)}`` buffers and per-row shapes."""
        env, obs, n, T = self.env, self.observation, theta.shape[0], self.max_steps
        self.stepped = True
        keys = ["features", ("next", "reward"), ("next", "done")] + (list(obs.in_keys) if obs is not None else [])
        ended = torch.arange(n, device=theta.device) >= real  # padded rows never hold the pass up
        buffers, trailing = {}, {}  # key -> (n, T, m) and its per-step shape: each step copied in
        action_shape, action_dtype = env.action_spec.shape, env.action_spec.dtype
        for t in range(T):
            a = self._actions(theta, td.get("features").reshape(n, -1))
            td.set("action", a.reshape(action_shape).to(action_dtype))
            td, following = env.step_and_maybe_reset(td)
            for key in keys:
                x = td.get(key).reshape(n, -1)
                if t == 0:  # the steps after the pass stopped stay zero: padding
                    buffers[key] = x.new_zeros(n, T, x.shape[-1])
                    trailing[key] = td.get(key).shape[len(env.batch_size):]
                buffers[key][:, t] = x
            ended |= td.get(("next", "done")).reshape(n)
            if bool(ended.all()):
                break
            td = following
        return buffers, trailing

    def close(self) -> None:
        self.env.close(raise_if_closed=False)
