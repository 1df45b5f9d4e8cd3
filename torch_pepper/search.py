"""Episodic policy search in ask/tell form: EM searches (PePPER, PoWER) and CMA-ES.

Every search has the same loop::

    theta = search.ask()          # (*B, H, d, p): each rollout's parameters, held per episode
    td = env.episode(theta)       # TensorDict [*B, H, T]
    search.tell(td)               # the update
    search.mean                   # (*B, d, p): the mean policy, evaluated like the others'
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from .objectives import PePPERLoss, PoWERLoss
from .policies import PePPERPolicy, PoWERPolicy

__all__ = ["ALGORITHMS", "COMPARISON", "EMSearch", "CMAESSearch", "make_search", "episode_returns"]

#: The algorithm names of the command line and results.json.
ALGORITHMS = (
    "pepper",
    "pepper-isotropic",
    "power-static",
    "power-diagonal",
    "power-full",
    "power-joint",
    "cmaes",
    "pepper-adaptive",
)

#: The seven algorithms of the thesis's comparison (DESIGN), run by ``torch-pepper arm``.
COMPARISON = ALGORITHMS[:7]

#: ``pepper-adaptive`` (beyond the thesis; measured on the arm, see the README): the run's
#: PePPER (its ``latent_dim``, diagonal noise) with REPS weighting of all rollouts under this
#: KL bound (credited as the task says, see ``make_search``'s ``credit``) and the exploration
#: measured from halfway between the old and the new mean.
ADAPTIVE_EPSILON = 1.0
ADAPTIVE_CENTRE = 0.5


def episode_returns(td: TensorDictBase, reward_key=("next", "reward")) -> Tensor:
    """Total reward of every rollout of a batch ``[*B, H, T]`` -> ``(*B, H)``, masked steps out."""
    from .functional import valid_mask

    r = td.get(reward_key).squeeze(-1)
    done = td.get(("next", "done"), None)
    if done is not None:
        r = torch.where(valid_mask(done.squeeze(-1)), r, torch.zeros_like(r))
    return r.sum(-1)


class EMSearch:
    """An EM policy search: a policy, its loss, and the generator that draws exploration.

    Args:
        policy: :class:`PePPERPolicy` or :class:`PoWERPolicy`.
        loss: the matching :class:`PePPERLoss` / :class:`PoWERLoss`.
        rollouts: ``H`` per iteration.
        generator: draws the exploration.
    """

    def __init__(self, policy, loss, *, rollouts: int, generator: torch.Generator) -> None:
        self.policy, self.loss, self.rollouts, self.generator = policy, loss, int(rollouts), generator

    def ask(self) -> Tensor:
        with torch.no_grad():
            return self.policy.sample_theta(self.rollouts, self.generator)

    def tell(self, td: TensorDictBase):
        return self.loss.em_step(td)

    @property
    def mean(self) -> Tensor:
        return self.policy.M.detach()

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.generator.set_state(state["generator"])


class CMAESSearch:
    """CMA-ES from the ``cma`` package (pycma), one ``CMAEvolutionStrategy`` per learner.

    It searches ``vec(Theta)`` (``d p`` dims) with ``x0 = vec(M0)``, ``sigma0 = sqrt(s0)``,
    ``popsize = H``, ``CMA_mu = k`` and every stopping tolerance off, so it runs all
    iterations; fitness = minus the rollout's return. Nothing of CMA-ES is re-implemented.

    Args:
        x0: ``(*B, d, p)`` initial means.
        init_variance: ``s0`` per parameter.
        rollouts: ``H`` (popsize). elites: ``k`` (``CMA_mu``).
        seed: learner ``b`` uses seed ``seed + b`` (pycma seeds numpy's global generator
            when it samples, so runs are repeatable only for a fixed seed).

    pycma's eigendecompositions run on numpy's BLAS: on a small, busy machine limit its
    threads (``threadpoolctl.threadpool_limits(1)``, as the command line does).
    """

    def __init__(
        self, x0: Tensor, *, init_variance: float, rollouts: int, elites: int, seed: int
    ) -> None:
        import cma

        if not 1 <= elites <= rollouts:
            raise ValueError(f"elites k={elites} must be between 1 and rollouts H={rollouts}")
        self.shape = x0.shape
        self.dtype, self.device = x0.dtype, x0.device
        flat = x0.reshape(-1, x0.shape[-2] * x0.shape[-1]).double().cpu().numpy()
        opts = {
            "popsize": int(rollouts),
            "CMA_mu": int(elites),
            "verbose": -9,
            "maxiter": float("inf"),
            "maxfevals": float("inf"),
            "tolfun": 0,
            "tolfunhist": 0,
            "tolfunrel": 0,
            "tolx": 0,
            "tolstagnation": float("inf"),
            "tolflatfitness": float("inf"),
            "tolconditioncov": float("inf"),
            "tolupsigma": float("inf"),
            "tolstdupsigma": float("inf"),  # cma's stdupsigma check, if present
        }
        known = cma.CMAOptions()
        opts = {k: v for k, v in opts.items() if k in known}
        self.rollouts = int(rollouts)
        self.es = [
            cma.CMAEvolutionStrategy(x, float(np.sqrt(init_variance)), dict(opts, seed=int(seed) + b))
            for b, x in enumerate(flat)
        ]
        self._asked: list | None = None

    def ask(self) -> Tensor:
        self._asked = [np.asarray(es.ask()) for es in self.es]  # each (H, d p)
        sols = torch.as_tensor(np.stack(self._asked), dtype=self.dtype, device=self.device)
        return sols.reshape(*self.shape[:-2], self.rollouts, *self.shape[-2:])

    def tell(self, td: TensorDictBase) -> None:
        if self._asked is None:
            raise RuntimeError("CMAESSearch.tell() without a matching ask()")
        returns = episode_returns(td).reshape(len(self.es), self.rollouts).double().cpu().numpy()
        if not np.isfinite(returns).all():
            raise ValueError("returns contain NaN or infinite values: the rollout data is broken")
        for es, sols, ret in zip(self.es, self._asked, returns):
            es.tell(list(sols), list(-ret))
        self._asked = None

    @property
    def mean(self) -> Tensor:
        m = np.stack([es.mean for es in self.es])
        return torch.as_tensor(m, dtype=self.dtype, device=self.device).reshape(self.shape)

    def state_dict(self) -> dict:
        return {"es": self.es}  # CMAEvolutionStrategy objects pickle

    def load_state_dict(self, state: dict) -> None:
        self.es = state["es"]


def make_search(
    algo: str,
    *,
    action_dim: int,
    feature_dim: int,
    batch_shape: Sequence[int],
    rollouts: int,
    elites: int,
    init_variance: float,
    latent_dim: int | str = 1,
    temperature: float | None = None,
    variance_floor: float = 1e-6,
    estep: str = "new-mean",
    credit: str = "episode",
    mean0: Tensor | None = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
):
    """Build one of :data:`ALGORITHMS` with the shared settings (the baselines are never
    weakened: they get the same rollouts, elites and initial exploration).

    ``latent_dim``: PePPER's ``n`` or ``"auto"``. ``pepper-adaptive`` ignores ``elites`` and
    ``temperature`` (REPS chooses its weights; :data:`ADAPTIVE_EPSILON`). ``credit``: how ``pepper-adaptive``'s REPS credits the
    steps of a rollout (:class:`~torch_pepper.objectives.PePPERLoss`): ``"episode"`` for tasks
    with dynamics, ``"features"`` for tasks whose step reward depends on that step's action
    alone (the arm). The thesis's algorithms always use the reward-to-go.

    ``mean0``: optional ``(*B, d, p)`` initial mean (default zero).
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGORITHMS)}")
    if not 1 <= elites <= rollouts:
        raise ValueError(f"elites k={elites} must be between 1 and the number of rollouts H={rollouts}")
    generator = torch.Generator(device=device or "cpu").manual_seed(seed)
    common = dict(action_dim=action_dim, feature_dim=feature_dim, init_variance=init_variance,
                  batch_shape=batch_shape, dtype=dtype, device=device)
    if mean0 is None:
        mean0 = torch.zeros(*batch_shape, action_dim, feature_dim, dtype=dtype, device=device)
    if algo == "cmaes":
        return CMAESSearch(mean0, init_variance=init_variance, rollouts=rollouts, elites=elites, seed=seed)
    loss_kw = dict(elites=elites, temperature=temperature, variance_floor=variance_floor)
    if algo.startswith("pepper"):
        noise = "isotropic" if algo == "pepper-isotropic" else "diagonal"
        policy = PePPERPolicy(latent_dim=latent_dim, noise=noise, generator=generator, **common)
        if algo == "pepper-adaptive":
            loss = PePPERLoss(policy, elites=None, weighting="reps", epsilon=ADAPTIVE_EPSILON, credit=credit,
                              exploration_centre=ADAPTIVE_CENTRE, variance_floor=variance_floor, generator=generator)
        else:
            loss = PePPERLoss(policy, estep=estep, generator=generator, **loss_kw)
    else:
        policy = PoWERPolicy(covariance=algo.split("-", 1)[1], **common)
        loss = PoWERLoss(policy, **loss_kw)
    with torch.no_grad():
        policy.M.copy_(mean0)
    return EMSearch(policy, loss, rollouts=rollouts, generator=generator)
