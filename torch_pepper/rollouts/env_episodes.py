"""The episodes :func:`torch_pepper.train` learns from: :class:`EnvEpisodes` plays one
parameter matrix per rollout on a torchrl env, in passes of its rows (here, or on a pool of
workers' players), and keeps each learner's observation statistics."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from ..functional import valid_mask
from ..modules.policies import THETA_KEY
from ..envs.feature_transforms import RunningMoments, statistics
from .passes import Pass, PassPlayer, flat_batch

__all__ = ["EnvEpisodes"]


class EnvEpisodes:
    """Plays one parameter matrix per rollout on a TorchRL env, ``a_t = Theta phi_t``.

    Args:
        rollout_env, eval_env: featured envs (``"features"`` in every step) of batch ``()`` or
            ``(n,)``; :meth:`evaluate` plays the mean policies on ``eval_env``, :meth:`episode`
            the rollouts on ``rollout_env``. Rows are played ``n`` at a time; a last, partial
            pass is padded.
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
            :class:`~torch_pepper.pools.players.PlayerPool` or
            :class:`~torch_pepper.pools.ray_players.RayPlayerPool` whose ``build(m)`` makes a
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

    def episode(self, theta: Tensor) -> TensorDictBase:
        """The rollouts: ``theta`` ``(*B, H, d, p)`` -> ``[*B, H, T]`` on the rollout env or the pool."""
        return self._play(theta, "rollout")

    def evaluate(self, mean: Tensor) -> TensorDictBase:
        """The mean policies' evaluation: ``mean`` ``(*B, d, p)`` -> ``[*B, N, T]``, ``N =
        eval_episodes`` episodes each on the evaluation env."""
        return self._play(mean.unsqueeze(-3).expand(*mean.shape[:-2], self.eval_episodes, *mean.shape[-2:]), "eval")

    @torch.no_grad()
    def _play(self, theta: Tensor, which: str) -> TensorDictBase:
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
