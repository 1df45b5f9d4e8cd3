"""Episodic policy search in ask/tell form: EM searches (PePPER, PoWER), CMA-ES and the peers.

Every search is a :class:`Search` and has the same loop::

    theta = search.ask()          # (*B, H, d, p): each rollout's parameters, held per episode
    td = env.episode(theta)       # TensorDict [*B, H, T]
    search.tell(td)               # the update
    search.mean                   # (*B, d, p): the mean policy, evaluated like the others'

:data:`REGISTRY` maps each algorithm name to its :class:`Algorithm` entry (its builder);
:func:`make_search` builds one by name. The peers share :class:`PeerSearch` (the checked
settings, ask/tell pairing); those drawing from a generator of their own (PI^BB, PI^2, ARS)
are :class:`GaussianSearch`. A new peer is one file and one entry in :data:`REGISTRY`.
"""

from .ars import ARSSearch
from .base import PeerSearch, Search, SearchSettings, episode_returns
from .cmaes import CMAESSearch
from .em import EMSearch, PePPERSearch
from .gaussian import GaussianSearch
from .pi2 import PI2Search
from .pibb import PIBBSearch
from .registry import ADAPTIVE_CENTRE, ADAPTIVE_EPSILON, ADAPTIVE_MIRRORED, COMPARISON, REGISTRY, Algorithm, make_search

__all__ = [
    "ADAPTIVE_CENTRE",
    "ADAPTIVE_EPSILON",
    "ADAPTIVE_MIRRORED",
    "COMPARISON",
    "REGISTRY",
    "ARSSearch",
    "Algorithm",
    "CMAESSearch",
    "EMSearch",
    "GaussianSearch",
    "PI2Search",
    "PIBBSearch",
    "PePPERSearch",
    "PeerSearch",
    "Search",
    "SearchSettings",
    "episode_returns",
    "make_search",
]
