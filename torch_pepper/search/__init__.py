"""Episodic policy search in ask/tell form: EM searches (PePPER, PoWER), CMA-ES and the peers.

Every search is a :class:`Search` and has the same loop::

    theta = search.ask()          # (*B, H, d, p): each rollout's parameters, held per episode
    td = env.episode(theta)       # TensorDict [*B, H, T]
    search.tell(td)               # the update
    search.mean                   # (*B, d, p): the mean policy, evaluated like the others'

:data:`REGISTRY` maps each algorithm name to its :class:`Algorithm` entry (its builder and
its options class, e.g. :class:`AdaptiveOptions`); :func:`make_search` builds one by name from
the shared :class:`SearchSettings` and the algorithm's own options. The peers share :class:`PeerSearch` (the checked
settings, ask/tell pairing); those drawing from a generator of their own (PI^BB, PI^2, ARS)
are :class:`GaussianSearch`. A new peer is one file and one entry in :data:`REGISTRY`.
"""

from .ars import ARSSearch
from .base import NoOptions, PeerSearch, Search, SearchSettings, episode_returns
from .cmaes import CMAESSearch
from .em import EMSearch, PePPEROptions, PePPERSearch, PoWEROptions
from .gaussian import GaussianSearch
from .pi2 import PI2Options, PI2Search
from .pibb import PIBBOptions, PIBBSearch
from .pepper_adaptive import ADAPTIVE_CENTRE, ADAPTIVE_EPSILON, ADAPTIVE_MIRRORED, AdaptiveOptions
from .registry import COMPARISON, REGISTRY, Algorithm, make_search

__all__ = [
    "ADAPTIVE_CENTRE",
    "ADAPTIVE_EPSILON",
    "ADAPTIVE_MIRRORED",
    "COMPARISON",
    "REGISTRY",
    "ARSSearch",
    "AdaptiveOptions",
    "Algorithm",
    "CMAESSearch",
    "EMSearch",
    "GaussianSearch",
    "NoOptions",
    "PI2Options",
    "PI2Search",
    "PIBBOptions",
    "PIBBSearch",
    "PePPEROptions",
    "PePPERSearch",
    "PeerSearch",
    "PoWEROptions",
    "Search",
    "SearchSettings",
    "episode_returns",
    "make_search",
]
