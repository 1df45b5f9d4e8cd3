"""torch_pepper: PePPER (policy search with probabilistic principal component exploration in
the action space, K. S. Luck 2014), PoWER and CMA-ES baselines, as TorchRL pieces."""

from . import functional
from .features import GaussianTimeFeatures
from .latent import LatentDimRule
from .objectives import PePPERLoss, PoWERLoss
from .policies import EpisodicActor, PePPERPolicy, PoWERPolicy

__version__ = "0.1.0"

__all__ = [
    "functional",
    "GaussianTimeFeatures",
    "PePPERPolicy",
    "LatentDimRule",
    "PoWERPolicy",
    "EpisodicActor",
    "PePPERLoss",
    "PoWERLoss",
]
