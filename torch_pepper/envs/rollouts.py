"""Playing one parameter matrix per rollout on a torchrl env: :class:`EnvEpisodes`, the
episodes :func:`torch_pepper.train` learns from."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type

from ..functional import valid_mask
from ..modules.policies import THETA_KEY
from .feature_transforms import ObservationFeatures, RunningMoments, feature_transform, find_transform, statistics

__all__ = ["EnvEpisodes", "EnvSetupError", "FeaturedEnvPlayers", "Pass", "PassPlayer", "action_dim", "flat_batch", "innermost"]


class EnvSetupError(ValueError):
    """The env cannot be trained on as it was given (an id Gymnasium does not know, discrete
    actions, no time limit, ...): raised while the envs are built, before a run writes anything.

    Attributes:
        problem: what is wrong.
        keyword, value: the ``train`` argument that fixes it and a value to give it (the
            message then ends "pass keyword=value"), or None and "": the message is the problem.
    """

    def __init__(self, problem: str, keyword: str | None = None, value: str = "") -> None:
        self.problem, self.keyword, self.value = problem, keyword, value
        super().__init__(problem if keyword is None else f"{problem}: pass {keyword}={value}")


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
    ``player(pass) -> TensorDict [n, T]`` (the keys of :class:`EnvEpisodes`, without the theta key).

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
        keys = ["features", ("next", "reward"), ("next", "done")] + (list(obs.in_keys) if obs is not None else [])
        td = env.reset(_reset_every_row(env) if self.stepped else None)
        self.stepped = True
        ended = torch.arange(n, device=theta.device) >= job.real  # padded rows never hold the pass up
        buffers, trailing = {}, {}  # key -> (n, T, m) and its per-step shape: each step copied in
        action_shape, action_dtype = env.action_spec.shape, env.action_spec.dtype
        for t in range(T):
            phi = td.get("features").reshape(n, -1).to(self.dtype)
            a = (theta @ phi.unsqueeze(-1)).squeeze(-1)  # (n, d)
            if self.bounds is not None:
                a = torch.minimum(torch.maximum(a, self.bounds[0]), self.bounds[1])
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
        out = TensorDict({key: buf.reshape(n, T, *trailing[key]) for key, buf in buffers.items()}, batch_size=[n, T])
        # done from each row's first end on: the env's later episodes in a row, and the padding
        done = out.get(("next", "done"))
        out.set(("next", "done"), done.to(torch.long).cumsum(1) > 0)
        phi = out.get("features").to(self.dtype)
        out.set("features", phi)
        out.set("action", (theta.unsqueeze(1) @ phi.unsqueeze(-1)).squeeze(-1))  # Theta phi, unclipped
        out.set(("next", "reward"), out.get(("next", "reward")).to(self.dtype))
        return out

    def close(self) -> None:
        self.env.close(raise_if_closed=False)


@dataclass
class FeaturedEnvPlayers:
    """``build(m)`` of a worker pool (:mod:`torch_pepper.envs.player_pool`): a
    :class:`PassPlayer` of ``make_env(num_envs=m)`` under the feature transform
    ``feature_transform(features, **transform)``; picklable where ``make_env`` is.
    """

    make_env: Callable[..., EnvBase]
    features: str
    transform: dict
    max_steps: int
    common_starts: bool = False
    dtype: torch.dtype = torch.float64

    def __call__(self, m: int) -> PassPlayer:
        from .building import make_checked  # building imports this module

        featured = TransformedEnv(make_checked(self.make_env, m), feature_transform(self.features, **self.transform), auto_unwrap=False)
        return PassPlayer(featured, max_steps=self.max_steps, dtype=self.dtype, common_starts=self.common_starts)


class EnvEpisodes:
    """Plays one parameter matrix per rollout on a TorchRL env, ``a_t = Theta phi_t``.

    Args:
        rollout_env, eval_env: featured envs (``"features"`` in every step) of batch ``()`` or
            ``(n,)``; the mean policy is played on ``eval_env`` (under torchrl's
            ``ExplorationType.DETERMINISTIC``, as the runner evaluates), the rollouts on
            ``rollout_env``. Rows are played ``n`` at a time; a last, partial pass is padded.
        max_steps: ``T``; a pass stops once every real row's episode has ended.
        groups: ``B``, the learners: each keeps its own observation statistics.
        seed: every pass first seeds the env with ``seed`` plus the pass count (restored
            with :meth:`state_dict`), so a resumed run plays the same episodes.
        dtype: of the features, actions and ``Theta`` the episodes return.
        eval_episodes: ``N``, the episodes the mean policy plays per evaluation; its
            TensorDict then has ``N`` rows per learner, ``[*B, N, T]``.
        common_starts: common random numbers: each row of the env is seeded alone, every
            rollout of one call (an iteration) with the same seed, ``seed + N + calls`` so far,
            and the evaluation's episode ``j`` always with ``seed + j`` (a Gymnasium env
            under torchrl's ``GymWrapper`` only). The rollouts of an iteration then differ
            only by their parameters, and the curves of the mean policy only by the policy.
        pool: instead of ``rollout_env`` (then None): a
            :class:`~torch_pepper.envs.player_pool.PlayerPool` or
            :class:`~torch_pepper.envs.player_pool.RayPlayerPool` whose ``build(m)`` makes a
            :class:`PassPlayer` of ``m`` rows of the same featured env. Each call's rollouts
            are one pass, worker ``k`` playing rows ``k m .. (k + 1) m - 1`` (``m = ceil(N / W)``)
            with the env seeded ``seed + passes + k m``: for an env that seeds its row ``i``
            with the seed plus ``i`` (a Gymnasium vector env) the episodes of one env of all
            the rows. The evaluations stay on ``eval_env``, in this process.

    ``episode(theta)``: ``theta`` ``(*B, H, d, p)`` -> TensorDict ``[*B, H, T]`` with
    ``"features"``, ``"action"`` (``Theta phi``, before the env's action bounds clip it),
    ``("next", "reward")``, ``("next", "done")`` (True from each episode's last step on),
    ``("exploration", "theta")`` (the rollout's ``Theta``) and the raw observations the
    features read. Afterwards the observations of the valid steps
    are folded into each learner's statistics (:class:`ObservationFeatures`): the features
    stay frozen within every call.
    """

    def __init__(self, rollout_env: EnvBase | None, eval_env: EnvBase, *, max_steps: int, groups: int, seed: int,
                 dtype: torch.dtype = torch.float64, eval_episodes: int = 1, common_starts: bool = False,
                 pool=None) -> None:
        if isinstance(eval_episodes, bool) or not isinstance(eval_episodes, int) or eval_episodes < 1:
            raise ValueError(f"eval_episodes must be a whole number >= 1, got {eval_episodes!r}")
        if (rollout_env is None) == (pool is None):
            raise ValueError("EnvEpisodes plays the rollouts on rollout_env or on pool's players: give one of them")
        self.eval_episodes = eval_episodes
        self.max_steps, self.groups, self.seed, self.dtype = int(max_steps), int(groups), int(seed), dtype
        kw = dict(max_steps=max_steps, dtype=dtype, common_starts=common_starts)
        self.envs = {"eval": eval_env} if rollout_env is None else {"rollout": rollout_env, "eval": eval_env}
        players = {}  # one player per env: the rollout env may be the evaluation's too
        for env in self.envs.values():
            players.setdefault(id(env), PassPlayer(env, **kw))
        self.players = {k: players[id(e)] for k, e in self.envs.items()}
        self.pool = pool
        # the pool's players have the evaluation env's features (the same env, other rows)
        self.observation = {k: self.players.get(k, self.players["eval"]).observation for k in ("rollout", "eval")}
        obs = self.observation["rollout"]
        self.moments = None if obs is None else RunningMoments(obs.obs_dim, (self.groups,))
        self.bounds = self.players.get("rollout", self.players["eval"]).bounds
        self.passes = 0
        self.calls = 0  # of the rollouts (common starts seed by it)

    def restart(self) -> None:
        """Forget the statistics and the pass counts: a new algorithm starts as the first did."""
        self.passes = self.calls = 0
        if self.moments is not None:
            self.moments = RunningMoments(self.moments.mean.shape[-1], (self.groups,))

    def eval_seeds(self) -> list[int]:
        """The seed the next evaluation gives each learner's first episode, as a one-copy
        Gymnasium env replays it: with common starts ``seed``; else the seed of its pass plus
        its row in the pass (Gymnasium's vector env seeds its copy ``i`` with the seed plus ``i``)."""
        if self.players["eval"].seed_rows is not None:
            return [self.seed] * self.groups
        n = flat_batch(self.envs["eval"])
        rows = [b * self.eval_episodes for b in range(self.groups)]
        return [self.seed + self.passes + r // n + r % n for r in rows]

    def state_dict(self) -> dict:
        return {"passes": self.passes, "calls": self.calls,
                "moments": None if self.moments is None else self.moments.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.passes, self.calls = state["passes"], state.get("calls", 0)
        if self.moments is not None:
            self.moments.load_state_dict(state["moments"])

    @torch.no_grad()
    def episode(self, theta: Tensor) -> TensorDictBase:
        which = "eval" if exploration_type() == ExplorationType.DETERMINISTIC else "rollout"
        if which == "eval":  # the mean policies (*B, 1, d, p): N episodes each
            theta = theta.expand(*theta.shape[:-3], self.eval_episodes, *theta.shape[-2:])
        lead, (d, p) = theta.shape[:-2], theta.shape[-2:]
        device = self.envs["eval"].device
        rows = theta.reshape(-1, d, p).to(dtype=self.dtype, device=device)  # the search may live elsewhere
        N = rows.shape[0]
        if N % self.groups:
            raise ValueError(f"theta of shape {tuple(theta.shape)} does not split into {self.groups} learners")
        learner = torch.arange(self.groups).repeat_interleave(N // self.groups)
        if which == "eval":  # common starts: episode j of every learner seeded seed + j
            seeds = self.seed + torch.arange(N) % self.eval_episodes
        else:  # every rollout of this call alike
            seeds = torch.full((N,), self.seed + self.eval_episodes + self.calls)
            self.calls += 1
        if which == "rollout" and self.pool is not None:
            # one pass over the pool's players, consecutive blocks of m rows: block k seeded
            # seed + passes + k m, so each row gets the seed it gets in one env of W m rows
            W = self.pool.workers
            n = math.ceil(N / W)
            jobs, real, doing = [], [], []
            for k in range(W):
                idx = torch.arange(k * n, min((k + 1) * n, N))
                real.append(idx.numel())
                pad_row = int(idx[-1]) if idx.numel() else N - 1  # a partial block repeats a row
                take = torch.cat([idx, torch.full((n - idx.numel(),), pad_row)])
                jobs.append(self._job(rows[take], learner[take], real[-1], seeds[take].tolist(), first_row=k * n))
                doing.append(f"playing rollouts {k * n}-{k * n + real[-1] - 1} of {N}" if real[-1] else
                             f"standing by (no rollout of its own) in a pass of {N}")
            self.passes += 1
            parts = self.pool.play(jobs, n, doing)
            td = torch.cat([part[:r] for part, r in zip(parts, real)], 0)
        else:
            player, n = self.players[which], flat_batch(self.envs[which])
            parts = []
            for start in range(0, N, n):
                idx = torch.arange(start, min(start + n, N))
                pad = idx[-1:].expand(n - idx.numel())  # a partial last pass repeats its last row
                take = torch.cat([idx, pad])
                job = self._job(rows[take], learner[take], idx.numel(), seeds[take].tolist())
                self.passes += 1
                parts.append(player(job))
            td = torch.cat(parts, 0)[:N]
        td = td.reshape(*lead, self.max_steps)
        self._fold(td)
        # each rollout's Theta, held for its episode: a view, no copy per step
        td.set(THETA_KEY, rows.reshape(*lead, 1, d, p).expand(*lead, self.max_steps, d, p))
        return td

    def _job(self, theta: Tensor, learner: Tensor, real: int, seeds: list[int], first_row: int = 0) -> Pass:
        """The :class:`Pass` of ``theta`` ``(n, d, p)`` with the statistics of each row's learner."""
        loc = scale = None
        if self.moments is not None:
            loc, scale = (x[learner] for x in statistics(self.moments))
        return Pass(theta, loc, scale, real, seeds, self.seed + self.passes + first_row)

    def _fold(self, td: TensorDictBase) -> None:
        obs = self.observation["rollout"]
        if obs is None or self.moments is None:
            return
        td = td.select(("next", "done"), *obs.in_keys).reshape(self.groups, -1)  # [B, H T]
        mask = valid_mask(td.get(("next", "done")).reshape(self.groups, -1, self.max_steps)).reshape(self.groups, -1)
        self.moments.update(obs.observations(td), mask)
