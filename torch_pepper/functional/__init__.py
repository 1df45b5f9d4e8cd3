"""The maths of PePPER and PoWER as pure tensor functions (thesis Ch. 2-3).

No state, no ``nn.Module``, no TensorDict: every function takes tensors and returns tensors,
batched over any leading learner dims ``*B``. Equation numbers are the thesis's
(K. S. Luck, *Latent Space Reinforcement Learning*, TU Darmstadt 2014). One module per
equation group, every public function re-exported here:

- :mod:`.rewards`: reward checks, masks, reward-to-go (2.16), the exponential transform
  (2.13), the safe power-of-two scale, elite selection, feature credit;
- :mod:`.reps`: episode-based REPS weights (beyond the thesis);
- :mod:`.pepper`: the mean (3.16), the E-step (3.12, 3.13), W (3.20), D (3.31) / sigma^2
  (3.23), and the log-likelihoods they are stationary points of;
- :mod:`.power`: PoWER's covariance updates (2.17) and power-joint's;
- :mod:`.latent`: the automatic latent dimension's column operations;
- :mod:`.trust_region`: the KL and entropy of PePPER's search distribution and the step
  control that bounds them (beyond the thesis);
- :mod:`.step_size`: cumulative step-size adaptation of PePPER's exploration, with the null
  distribution of its per-step mean update (beyond the thesis);
- :mod:`.pi2`, :mod:`.pibb`, :mod:`.ars`: the peers' updates.

Shapes: ``d`` action dims, ``p`` features, ``n`` latent dims, ``H`` rollouts, ``T`` steps,
``N`` samples (the selected rollouts' unmasked steps flattened, ``N = k T``).

Samples that must not count (steps after an episode's end, rollouts not selected) simply
carry ``Q = 0``: every sum below is weighted by ``Q``, so they drop out exactly.

>>> import torch
>>> r = torch.tensor([[1.0, 2.0, 3.0]])
>>> reward_to_go(r)
tensor([[6., 5., 3.]])
"""

from . import ars, latent, pepper, pi2, pibb, power, reps, rewards, step_size, trust_region
from .ars import ars_update
from .latent import grow_latent_column, latent_column_variances, principal_axes, prune_latent_column
from .pepper import (
    COLLINEARITY_THRESHOLD,
    E_STEP_ROUNDING,
    EXCITATION_THRESHOLD,
    excited_features,
    feature_excitation,
    feature_weights,
    gaussian_log_likelihood,
    latent_moments,
    mean_update,
    pepper_e_step,
    pepper_expected_log_likelihood,
    pepper_marginal_log_likelihood,
    pepper_noise_update,
    pepper_w_update,
)
from .pi2 import (
    pi2_averaged_probabilities,
    pi2_costs,
    pi2_covariance,
    pi2_probabilities,
    pi2_step_updates,
    pi2_time_average,
    pi2_time_weights,
)
from .pibb import pibb_update, pibb_weights
from .power import (
    floor_covariance,
    power_covariance_update,
    power_diagonal_update,
    power_full_update,
    power_joint_update,
)
from .reps import reps_kl, reps_temperature, reps_weights
from .step_size import (csa_constants, csa_step, mean_step_null, mirrored_mean_step_null, mirrored_pairing,
                        symmetric_power, whitened_mean_step)
from .trust_region import (
    EMMoments,
    em_moments,
    entropy_projection,
    lowrank_logdet,
    pepper_entropy,
    pepper_kl,
    regularised_update,
    trust_region_share,
)
from .rewards import (
    check_rewards,
    effective_sample_size,
    exp_reward,
    feature_credit,
    gather_rollouts,
    reward_scale,
    reward_to_go,
    select_elites,
    valid_mask,
)

#: every submodule's public functions (each module's own ``__all__`` is the one list)
__all__ = [*rewards.__all__, *reps.__all__, *pepper.__all__, *power.__all__, *latent.__all__, *pibb.__all__,
           *ars.__all__, *pi2.__all__, *trust_region.__all__, *step_size.__all__]
