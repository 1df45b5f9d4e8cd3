"""The search registry (``search/registry.py``)."""

import pytest
import torch

from torch_pepper import names

torch.set_num_threads(1)


def test_algorithm_names_are_the_search_registry():
    from torch_pepper.search import REGISTRY

    assert tuple(REGISTRY) == names.ALGORITHMS


def test_pepper_adaptive_measures_its_exploration_from_the_old_mean_unless_told_otherwise():
    # the default centre, an explicit one, and an out-of-range one (PePPERLoss's error)
    from torch_pepper.search import ADAPTIVE_CENTRE, make_search

    kw = dict(action_dim=2, feature_dim=3, batch_shape=(2,), rollouts=6, elites=None, init_variance=0.1,
              latent_dim=1)
    assert ADAPTIVE_CENTRE == 1.0
    assert make_search("pepper-adaptive", **kw).loss.exploration_centre == 1.0
    assert make_search("pepper-adaptive", exploration_centre=0.5, **kw).loss.exploration_centre == 0.5
    assert make_search("pepper", **kw).loss.exploration_centre == 0.0  # the thesis's
    with pytest.raises(ValueError, match="pepper has no option exploration_centre; its options: credit, epsilon"):
        make_search("pepper", exploration_centre=0.5, **kw)  # an option is declared by its algorithm alone
    with pytest.raises(ValueError, match="exploration_centre"):
        make_search("pepper-adaptive", exploration_centre=1.5, **kw)


def test_pepper_adaptive_draws_mirrored_pairs_unless_told_otherwise():
    from torch_pepper.search import ADAPTIVE_MIRRORED, make_search

    kw = dict(action_dim=2, feature_dim=3, batch_shape=(2,), rollouts=6, elites=None, init_variance=0.1,
              latent_dim=1)
    assert ADAPTIVE_MIRRORED is True
    s = make_search("pepper-adaptive", **kw)
    assert s.mirrored and s.pairing.shape == (3, 6)  # the search declares the pairs and hands them to the loss
    theta = s.ask()
    assert torch.allclose(theta[:, :3] + theta[:, 3:], 2 * s.mean.unsqueeze(1), atol=1e-6)
    plain = make_search("pepper-adaptive", mirrored=False, **kw)
    assert not plain.mirrored and plain.pairing is None
    assert not make_search("pepper", **kw).mirrored  # the thesis's draws every rollout
    with pytest.raises(ValueError, match="pepper has no option mirrored"):
        make_search("pepper", mirrored=True, **kw)
