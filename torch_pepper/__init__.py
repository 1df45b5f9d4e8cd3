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
    "GaussianTimeFeatures": ".modules.time_features",
    "PePPERPolicy": ".modules.policies",
    "PoWERPolicy": ".modules.policies",
    "EpisodicActor": ".modules.actor",
    "LatentDimRule": ".modules.latent_dim",
    "PePPERLoss": ".objectives",
    "PoWERLoss": ".objectives",
    "train": ".experiment.train",
    "load_policy": ".playback.saved_policy",
    "split_episodes": ".rollouts.episode_split",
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
