"""The algorithm registry: every name of the command line and ``results.json`` maps to one
:class:`Algorithm` entry, its builder and what the runner needs to know of it. Adding an
algorithm is one entry here (and its name in :mod:`torch_pepper.names`, which the command
line reads without importing torch)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from types import MappingProxyType

import torch

from ..names import COMPARISON, missing_extra
from ..objectives import PePPERLoss, PoWERLoss
from ..modules.policies import PePPERPolicy, PoWERPolicy
from .ars import ARSSearch
from .base import Search, SearchSettings
from .cmaes import CMAESSearch
from .em import EMSearch, PePPERSearch
from .pi2 import PI2Search
from .pibb import PIBBSearch

__all__ = ["ADAPTIVE_CENTRE", "ADAPTIVE_EPSILON", "ADAPTIVE_MIRRORED", "COMPARISON", "PI2_COVARIANCES", "PI2_CREDITS",
           "REGISTRY", "Algorithm", "make_search"]

#: ``pepper-adaptive`` (beyond the thesis; measured in docs/peers.md): the run's PePPER (its
#: ``latent_dim``, diagonal noise) with REPS weighting of all rollouts under this KL bound
#: (credited as the task says, :attr:`SearchSettings.credit`), the exploration measured from
#: the old mean (:data:`ADAPTIVE_CENTRE`), mirrored rollouts (:data:`ADAPTIVE_MIRRORED`) and
#: cumulative step-size adaptation of the exploration (:attr:`SearchSettings.step_size`).
ADAPTIVE_EPSILON = 1.0
#: The old mean's share of the point ``pepper-adaptive`` measures its exploration from
#: (:attr:`SearchSettings.exploration_centre`): 1, the mean the rollouts were drawn around, as
#: CMA-ES's rank-mu update does. Only there is the residuals' scatter unbiased under random
#: selection -- from ``(1 - c) M' + c M_old`` it is ``1 - (1 - c^2) / mu_eff`` of the
#: exploration -- which is what the step-size adaptation presumes: it then alone decides
#: when the exploration narrows. 0.5 was the default before (docs/peers.md).
ADAPTIVE_CENTRE = 1.0
#: Whether ``pepper-adaptive`` draws its rollouts in mirrored pairs ``M +- X``
#: (:attr:`SearchSettings.mirrored`): within a pair the part of the returns linear in the
#: exploration cancels from the weighted mean step, so the same rollouts move the mean with
#: less noise; CSA then measures the pairs' steps against their own null
#: (:func:`~torch_pepper.functional.mirrored_pairing`). Measured in docs/peers.md.
ADAPTIVE_MIRRORED = True


@dataclass(frozen=True)
class Algorithm:
    """One algorithm of the registry.

    Attributes:
        name: its name on the command line and in ``results.json``.
        build: ``SearchSettings -> Search``.
        credit: True if its update credits the steps of a rollout as the task declares
            (``Task.credit``); its ``results.json`` entry then records the credit it used
            (:meth:`credit_for`), which is not part of the run's configuration.
        credits: the credit it uses for each credit a task declares, where they differ.
        batched: False if it loops over its learners in Python (a library's strategy per
            learner): slower per trial, so a parallel run starts it first.
    """

    name: str
    build: Callable[[SearchSettings], Search]
    credit: bool = False
    batched: bool = True
    credits: Mapping[str, str] = field(default_factory=dict)

    def credit_for(self, task_credit: str) -> str:
        """The credit this algorithm's update uses on a task that declares ``task_credit``."""
        return self.credits.get(task_credit, task_credit)


def _policy_kwargs(s: SearchSettings) -> dict:
    return dict(action_dim=s.action_dim, feature_dim=s.feature_dim, init_variance=s.init_variance,
                batch_shape=s.batch_shape, dtype=s.dtype, device=s.device)


def _generator(s: SearchSettings) -> torch.Generator:
    return torch.Generator(device=s.device or "cpu").manual_seed(s.seed)


def _em_weighting(s: SearchSettings) -> dict:
    """The EM losses' weighting keywords: top-k (default ``k = H / 2``, the thesis arm's 25
    of 50) or REPS (default: every rollout; rewards of any sign)."""
    if s.weighting == "reps":
        return dict(elites=s.elites, weighting="reps", epsilon=s.epsilon, credit=s.credit, temperature=s.temperature,
                    space=s.space)
    return dict(elites=s.elites_or(max(1, s.rollouts // 2)), weighting=s.weighting, temperature=s.temperature,
                space=s.space)


def _start(search: EMSearch, s: SearchSettings) -> EMSearch:
    with torch.no_grad():
        search.policy.M.copy_(s.initial_mean())
    return search


def _pepper(s: SearchSettings, *, noise: str) -> Search:
    """PePPER (Alg. 1 ``"isotropic"``, Alg. 2 ``"diagonal"``), weighted as ``s.weighting`` says."""
    g = _generator(s)
    policy = PePPERPolicy(latent_dim=s.latent_dim, noise=noise, generator=g, **_policy_kwargs(s))
    loss = PePPERLoss(policy, estep=s.estep, generator=g, variance_floor=s.variance_floor, **_em_weighting(s))
    return _start(PePPERSearch(policy, loss, rollouts=s.rollouts, generator=g), s)


def _pepper_adaptive(s: SearchSettings) -> Search:
    """PePPER (diagonal) with REPS weighting (:data:`ADAPTIVE_EPSILON`, the task's credit), the
    exploration measured from ``s.exploration_centre`` (:data:`ADAPTIVE_CENTRE` by default),
    mirrored rollouts if ``s.mirrored`` (:data:`ADAPTIVE_MIRRORED` by default) and
    ``s.step_size`` (CSA by default); ignores ``elites`` and ``temperature``."""
    g = _generator(s)
    centre = ADAPTIVE_CENTRE if s.exploration_centre is None else s.exploration_centre
    mirrored = ADAPTIVE_MIRRORED if s.mirrored is None else s.mirrored
    policy = PePPERPolicy(latent_dim=s.latent_dim, noise="diagonal", generator=g, **_policy_kwargs(s))
    loss = PePPERLoss(policy, elites=None, weighting="reps", epsilon=ADAPTIVE_EPSILON, credit=s.credit,
                      exploration_centre=centre, step_size=s.step_size, mirrored=mirrored,
                      variance_floor=s.variance_floor, generator=g, space=s.space)
    return _start(PePPERSearch(policy, loss, rollouts=s.rollouts, generator=g, mirrored=mirrored), s)


def _power(s: SearchSettings, *, covariance: str) -> Search:
    """PoWER with the given exploration covariance, weighted as ``s.weighting`` says."""
    g = _generator(s)
    policy = PoWERPolicy(covariance=covariance, **_policy_kwargs(s))
    loss = PoWERLoss(policy, variance_floor=s.variance_floor, **_em_weighting(s))
    return _start(EMSearch(policy, loss, rollouts=s.rollouts, generator=g), s)


def _cmaes(s: SearchSettings, *, diagonal: bool = False) -> Search:
    """CMA-ES (pycma), ``elites`` its ``CMA_mu`` (None: pycma's own default, ``popsize // 2``)."""
    return CMAESSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, elites=s.elites,
                       seed=s.seed, diagonal=diagonal)


def _pibb(s: SearchSettings) -> Search:
    """PI^BB with its paper's eliteness h = 10 over all rollouts; ignores ``elites``."""
    return PIBBSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts,
                      variance_floor=s.variance_floor, seed=s.seed)


def _ars(s: SearchSettings) -> Search:
    """ARS V2-t: ``N = H / 2`` antithetic pairs, exploration ``nu = sqrt(s0)`` (fixed), step
    ``alpha = nu / 4`` (:data:`~torch_pepper.search.ars.DEFAULT_STEP_RATIO`), the top
    ``b = k / 2`` directions (``k`` elites of ``H`` rollouts: the same share), ``b = N / 2``
    without ``elites``; ignores ``temperature``."""
    # without elites: ARSSearch's own default, b = N / 2
    top = None if s.elites is None else max(1, min(s.rollouts // 2, s.elites // 2))
    return ARSSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, top=top, seed=s.seed)


#: PI^2's credit for each task credit: on a task whose step reward depends on that step's
#: action alone (``"features"``), each step's own cost (``"step"``), the stronger of the two
#: on the arm at every initial variance (docs/design.md section 7).
PI2_CREDITS = MappingProxyType({"features": "step"})
#: PI^2's covariance for each of its credits: the paper's temporal average where every step's
#: probability rests on that step's own cost, the first step's (the whole episode's
#: cost-to-go) under episode credit; each the stronger where measured (the arm;
#: InvertedPendulum-v5), docs/design.md section 7.
PI2_COVARIANCES = MappingProxyType({"episode": "first", "features": "average", "step": "average"})


def _pi2(s: SearchSettings) -> Search:
    """PI^2-CMA with its paper's eliteness h = 10 over all rollouts, credited for the task's
    credit as :data:`PI2_CREDITS` says, its covariance as :data:`PI2_COVARIANCES` says;
    ignores ``elites`` and ``temperature``."""
    credit = PI2_CREDITS.get(s.credit, s.credit)
    return PI2Search(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, credit=credit,
                     covariance=PI2_COVARIANCES.get(credit, "average"), variance_floor=s.variance_floor,
                     seed=s.seed)


def _evotorch(s: SearchSettings, *, algo: str) -> Search:
    """SNES or PGPE-with-ClipUp from evotorch (the ``[peers]`` extra), evotorch's own update
    rules and recommended settings (:mod:`torch_pepper.search.nes`,
    :mod:`torch_pepper.search.pgpe`), from the same initial mean and standard deviation
    ``sqrt(s0)`` as every other algorithm, ``H`` rollouts a population, seed ``seed + b`` for
    learner ``b``; ignores ``elites`` (both weigh every rollout by its rank) and
    ``temperature`` (ranks ignore the returns' scale)."""
    line = missing_extra([algo])
    if line is not None:
        raise ModuleNotFoundError(line, name="evotorch")
    if algo == "snes":  # imports evotorch (and ray) only when asked for
        from .nes import SNESSearch as cls
    else:
        from .pgpe import PGPESearch as cls
    return cls(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, seed=s.seed)


#: Every algorithm's :class:`Algorithm` entry by its name, in the order the command line lists
#: them (the names alone, without torch: :data:`torch_pepper.names.ALGORITHMS`).
REGISTRY: Mapping[str, Algorithm] = MappingProxyType({a.name: a for a in (
    Algorithm("pepper", partial(_pepper, noise="diagonal")),
    Algorithm("pepper-isotropic", partial(_pepper, noise="isotropic")),
    Algorithm("power-static", partial(_power, covariance="static")),
    Algorithm("power-diagonal", partial(_power, covariance="diagonal")),
    Algorithm("power-full", partial(_power, covariance="full")),
    Algorithm("power-joint", partial(_power, covariance="joint")),
    Algorithm("cmaes", _cmaes, batched=False),
    Algorithm("pepper-adaptive", _pepper_adaptive, credit=True),
    Algorithm("sep-cmaes", partial(_cmaes, diagonal=True), batched=False),
    Algorithm("pibb", _pibb),
    Algorithm("ars", _ars),
    Algorithm("pi2", _pi2, credit=True, credits=PI2_CREDITS),
    Algorithm("snes", partial(_evotorch, algo="snes")),
    Algorithm("pgpe", partial(_evotorch, algo="pgpe")),
)})


def make_search(algo: str, **settings) -> Search:
    """Build one of :data:`REGISTRY` with the shared settings (keywords of
    :class:`SearchSettings`: ``action_dim``, ``feature_dim``, ``batch_shape``, ``rollouts``,
    ``elites``, ``init_variance``, and optionally ``latent_dim``, ``temperature``,
    ``variance_floor``, ``estep``, ``weighting``, ``epsilon``, ``credit``, ``mean0``, ``seed``,
    ``dtype``, ``device``).

    >>> s = make_search("pepper", action_dim=3, feature_dim=2, batch_shape=(4,), rollouts=6,
    ...                 elites=3, init_variance=0.1, latent_dim=1)
    >>> s.ask().shape, s.latent_dims.tolist()
    (torch.Size([4, 6, 3, 2]), [1, 1, 1, 1])
    """
    if algo not in REGISTRY:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(REGISTRY)}")
    return REGISTRY[algo].build(SearchSettings(**settings))
