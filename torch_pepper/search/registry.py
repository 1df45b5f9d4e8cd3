"""The algorithm registry: every name of the command line and ``results.json`` maps to one
:class:`Algorithm` entry: its builder, its options class and what the runner needs to know
of it. Adding an algorithm is one file (its search, options and builder) and one entry here;
``tests/search/test_registry.py`` says what else names it (the command line's list in
:mod:`torch_pepper.names`, read without torch, and the figures' colours)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from types import MappingProxyType
from typing import Any

from ..names import COMPARISON, missing_extra
from .ars import build_ars
from .base import NoOptions, Search, SearchSettings
from .cmaes import build_cmaes
from .em import PePPEROptions, PoWEROptions, build_pepper, build_power
from .pepper_adaptive import AdaptiveOptions, build_pepper_adaptive
from .pi2 import PI2_CREDITS, PI2Options, build_pi2
from .pibb import PIBBOptions, build_pibb

__all__ = ["COMPARISON", "REGISTRY", "Algorithm", "make_search"]

_SHARED = frozenset(f.name for f in dataclasses.fields(SearchSettings))


@dataclass(frozen=True)
class Algorithm:
    """One algorithm of the registry.

    Attributes:
        name: its name on the command line and in ``results.json``.
        build: ``(SearchSettings, options) -> Search``.
        options: its options' frozen dataclass, with their defaults (:class:`NoOptions`: none).
        credit: True if its ``results.json`` entry records the credit its update used on the
            task (:meth:`credit_for`).
        credits: the credit it uses for each credit a task declares, where they differ.
        batched: False if it loops over its learners in Python (a library's strategy per
            learner): slower per trial, so a parallel run starts it first.
    """

    name: str
    build: Callable[[SearchSettings, Any], Search]
    options: type = NoOptions
    credit: bool = False
    batched: bool = True
    credits: Mapping[str, str] = field(default_factory=dict)

    def credit_for(self, task_credit: str) -> str:
        """The credit this algorithm's update uses on a task that declares ``task_credit``."""
        return self.credits.get(task_credit, task_credit)

    @property
    def option_names(self) -> frozenset[str]:
        return frozenset(f.name for f in dataclasses.fields(self.options))

    def options_from(self, values: Mapping[str, Any]) -> Any:
        """Its options from a run's ``values``, of which it takes the ones it declares."""
        return self.options(**{k: v for k, v in values.items() if k in self.option_names})

    def make(self, settings: SearchSettings, **options) -> Search:
        """The search for ``settings``; a ValueError for an option it does not declare."""
        unknown = sorted(set(options) - self.option_names)
        if unknown:
            known = ", ".join(sorted(self.option_names)) or "none"
            raise ValueError(f"{self.name} has no option {', '.join(unknown)}; its options: {known} (shared "
                             f"settings: {', '.join(sorted(_SHARED))})")
        return self.build(settings, self.options(**options))


def _evotorch(s: SearchSettings, o: NoOptions, *, algo: str) -> Search:
    """SNES or PGPE-with-ClipUp from evotorch (the ``[peers]`` extra, imported only when built):
    evotorch's own update rules and recommended settings (:mod:`torch_pepper.search.nes`,
    :mod:`torch_pepper.search.pgpe`), seed ``seed + b`` for learner ``b``; every rollout
    weighs by its rank, so ``elites`` does not apply."""
    line = missing_extra([algo])
    if line is not None:
        raise ModuleNotFoundError(line, name="evotorch")
    if algo == "snes":
        from .nes import SNESSearch as cls
    else:
        from .pgpe import PGPESearch as cls
    return cls(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, seed=s.seed)


#: Every algorithm's :class:`Algorithm` entry by its name, in the order the command line lists
#: them (the names alone, without torch: :data:`torch_pepper.names.ALGORITHMS`).
REGISTRY: Mapping[str, Algorithm] = MappingProxyType({a.name: a for a in (
    Algorithm("pepper", partial(build_pepper, noise="diagonal"), PePPEROptions),
    Algorithm("pepper-isotropic", partial(build_pepper, noise="isotropic"), PePPEROptions),
    Algorithm("power-static", partial(build_power, covariance="static"), PoWEROptions),
    Algorithm("power-diagonal", partial(build_power, covariance="diagonal"), PoWEROptions),
    Algorithm("power-full", partial(build_power, covariance="full"), PoWEROptions),
    Algorithm("power-joint", partial(build_power, covariance="joint"), PoWEROptions),
    Algorithm("cmaes", build_cmaes, batched=False),
    Algorithm("pepper-adaptive", build_pepper_adaptive, AdaptiveOptions, credit=True),
    Algorithm("sep-cmaes", partial(build_cmaes, diagonal=True), batched=False),
    Algorithm("pibb", build_pibb, PIBBOptions),
    Algorithm("ars", build_ars),
    Algorithm("pi2", build_pi2, PI2Options, credit=True, credits=PI2_CREDITS),
    Algorithm("snes", partial(_evotorch, algo="snes")),
    Algorithm("pgpe", partial(_evotorch, algo="pgpe")),
)})


def make_search(algo: str, **settings) -> Search:
    """Build one of :data:`REGISTRY`: the keywords of :class:`SearchSettings` (``action_dim``,
    ``feature_dim``, ``batch_shape``, ``rollouts``, ``elites``, ``init_variance``, ``mean0``,
    ``seed``, ``dtype``, ``device``) and the algorithm's own options (its entry's ``options``).

    Raises:
        ValueError: an unknown algorithm, an option it does not have, or a bad value.

    >>> s = make_search("pepper", action_dim=3, feature_dim=2, batch_shape=(4,), rollouts=6,
    ...                 elites=3, init_variance=0.1, latent_dim=1)
    >>> s.ask().shape, s.latent_dims.tolist()
    (torch.Size([4, 6, 3, 2]), [1, 1, 1, 1])
    """
    if algo not in REGISTRY:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(REGISTRY)}")
    shared = {k: v for k, v in settings.items() if k in _SHARED}
    options = {k: v for k, v in settings.items() if k not in _SHARED}
    return REGISTRY[algo].make(SearchSettings(**shared), **options)
