"""The algorithm names of the command line and ``results.json``, importable without torch.

The builders behind these names are :mod:`torch_pepper.search`'s registry, whose keys equal
:data:`ALGORITHMS` (a test checks it); this module exists so that ``torch-pepper --help``
can list and check the names without importing torch.
"""

from __future__ import annotations

import importlib.util

__all__ = ["ALGORITHMS", "COMPARISON", "DEFAULT_ALGORITHM", "DEFAULT_FEATURES", "EXTRAS", "FEATURE_KINDS", "OPTIONAL", "PAIRED", "PEERS", "SPACES", "WEIGHTINGS",
           "installed", "missing_extra"]

#: Every algorithm name, in the order the command line lists them.
ALGORITHMS = (
    "pepper",
    "pepper-isotropic",
    "power-static",
    "power-diagonal",
    "power-full",
    "power-joint",
    "cmaes",
    "pepper-adaptive",
    "sep-cmaes",
    "pibb",
    "ars",
    "pi2",
    "snes",
    "pgpe",
)

#: The seven algorithms of the thesis's comparison, run by ``torch-pepper arm``.
COMPARISON = ALGORITHMS[:7]

#: The methods a robot-learning user would pick instead (``--algos peers``).
PEERS = ("sep-cmaes", "pibb", "ars", "pi2", "snes", "pgpe")

#: The algorithms whose rollouts are antithetic pairs (``M + e``, ``M - e``): ``H`` must be even.
PAIRED = ("ars", "pgpe")

#: The feature choices of :func:`torch_pepper.train` and ``torch-pepper gym --features``:
#: time (open loop), the observation (feedback), or both.
FEATURE_KINDS = ("time", "observation", "time+observation")

#: The defaults of :func:`torch_pepper.train` and ``torch-pepper gym``: the recommended
#: algorithm, and feedback features (Gymnasium's tasks draw random start states, which an
#: open-loop movement of time features cannot react to).
DEFAULT_ALGORITHM = "pepper-adaptive"
DEFAULT_FEATURES = "observation"

#: How the EM losses weigh rollouts: the thesis's top-k, or REPS (signed returns).
WEIGHTINGS = ("topk", "reps")

#: Where the EM losses fit the exploration: every step's action (the thesis), or the
#: rollouts' recorded parameters.
SPACES = ("action", "parameter")

#: The algorithms that need a module outside the core install: name -> that module.
OPTIONAL = {"snes": "evotorch", "pgpe": "evotorch"}

#: The pip extra of the project that installs each of those modules.
EXTRAS = {"evotorch": "peers"}


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent that is no package, a module whose __spec__ is None
        return False


def installed(algos) -> list[str]:
    """The names of ``algos`` that can run here: every one whose optional module (if any, see
    :data:`OPTIONAL`) is installed. Nothing is imported.

    >>> installed(["pepper", "pibb"])
    ['pepper', 'pibb']
    """
    return [a for a in algos if a not in OPTIONAL or _found(OPTIONAL[a])]


def missing_extra(algos) -> str | None:
    """One line saying what to install for those of ``algos`` that cannot run here (e.g.
    ``"snes needs evotorch: pip install -e '.[peers]'"``), or None if all of them can."""
    missing: dict[str, list[str]] = {}
    for a in algos:
        if a in OPTIONAL and not _found(OPTIONAL[a]):
            missing.setdefault(OPTIONAL[a], []).append(a)
    if not missing:
        return None
    return "; ".join(f"{' and '.join(names)} need{'s' if len(names) == 1 else ''} {module}: "
                     f"pip install -e '.[{EXTRAS[module]}]'" for module, names in missing.items())
