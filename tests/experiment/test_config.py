"""``RunConfig`` (``experiment/config.py``) refuses nonsensical settings by name."""

import math

import pytest
import torch

from tests.helpers import small_config

torch.set_num_threads(1)


@pytest.mark.parametrize("setting, value", [
    ("trials", 0), ("trials", -1), ("iterations", -1), ("algos", []), ("algos", ["pepper", "pepper"]),
    ("algos", ["nope"]), ("rollouts", 0), ("elites", 0), ("elites", 7), ("latent_dim", 0),
    ("variance_floor", -1.0), ("variance_floor", 0.0), ("variance_floor", math.nan),
    ("checkpoint_every", -1.0), ("checkpoint_every", math.nan), ("init_variance", 0.0),
    ("init_variance", -1.0), ("init_variance", math.nan), ("init_variance", math.inf), ("device", "foo"),
])
def test_nonsensical_configurations_are_refused_by_name(setting, value):
    with pytest.raises(ValueError, match=f"RunConfig.{setting}"):
        small_config(**{setting: value})
