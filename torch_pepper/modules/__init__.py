"""The torch modules: the policies with their per-episode exploration (:class:`PePPERPolicy`,
:class:`PoWERPolicy` and PoWER's covariance kinds), the actor that plays them in TorchRL
(:class:`EpisodicActor`), the rule that grows and prunes PePPER's latent dims
(:class:`LatentDimRule`) and the thesis's time features (:class:`GaussianTimeFeatures`)."""

from .actor import EpisodicActor
from .covariances import power_covariance
from .latent_dim import AutoLatentDim, LatentDimRule
from .policies import DEFAULT_INIT_VARIANCE, THETA_KEY, EpisodicPolicy, PePPERPolicy, PoWERPolicy
from .time_features import GaussianTimeFeatures

__all__ = ["AutoLatentDim", "DEFAULT_INIT_VARIANCE", "EpisodicActor", "EpisodicPolicy", "GaussianTimeFeatures",
           "LatentDimRule", "PePPERPolicy", "PoWERPolicy", "THETA_KEY", "power_covariance"]
