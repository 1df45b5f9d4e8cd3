"""EM objectives in torchrl's ``LossModule`` mould: ``forward`` for the loss, ``em_step`` for
the closed-form update written into the policy in place (no optimiser).

- :mod:`.base`: the shared input checks, weights and elite selection (``prepare``);
- :mod:`.weighting`: the rollout weightings (top-k, REPS) and REPS credits (episode, features);
- :mod:`.pepper`: :class:`PePPERLoss`; :mod:`.power`: :class:`PoWERLoss`.
"""

from .base import EMBatch
from .pepper import PePPERLoss
from .power import PoWERLoss
from .weighting import REPS, EpisodeCredit, FeatureCredit, RolloutWeighting, TopK, make_weighting

__all__ = ["PePPERLoss", "PoWERLoss", "EMBatch", "RolloutWeighting", "TopK", "REPS", "EpisodeCredit",
           "FeatureCredit", "make_weighting"]
