"""torch_pepper: PePPER (policy search with probabilistic principal component exploration in
the action space, K. S. Luck 2014), PoWER and CMA-ES baselines, as TorchRL pieces.

The names below are imported on first use (PEP 562), so that ``torch-pepper --help`` and
``--version`` start without loading torch.
"""

import importlib
from importlib.metadata import version as _version

__version__ = _version("torch-pepper")

#: public name -> the module that defines it
_EXPORTS = {
    "GaussianTimeFeatures": ".features",
    "PePPERPolicy": ".policies",
    "PoWERPolicy": ".policies",
    "EpisodicActor": ".policies",
    "LatentDimRule": ".latent",
    "PePPERLoss": ".objectives",
    "PoWERLoss": ".objectives",
    "train": ".training",
    "load_policy": ".saved",
    "split_episodes": ".episodes",
}

__all__ = ["functional", *_EXPORTS]


def __getattr__(name: str):
    if name == "functional":
        return importlib.import_module(".functional", __name__)
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module 'torch_pepper' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
