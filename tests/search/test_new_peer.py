"""Adding a peer is one file and one registry entry: the smallest real one, a random search
on :class:`~torch_pepper.search.GaussianSearch`, registered for these tests alone, built by
``make_search``, learning a quadratic; the base gives it the checks and exact resume."""

import math
from types import MappingProxyType

import pytest
import torch
from tensordict import TensorDict

from torch_pepper.search import Algorithm, GaussianSearch, NoOptions, Search, SearchSettings, make_search, registry

torch.set_num_threads(1)


class EliteMeanSearch(GaussianSearch):
    """Random search: ``H`` rollouts ``M + sqrt(s0) z``, the mean moved to the average of the
    ``k`` best (``k = 1`` without ``elites``); the step stays ``sqrt(s0)``."""

    label = "elite-mean"

    def _sample(self):
        theta = self._mean.unsqueeze(-3) + math.sqrt(self.init_variance) * self.draw()  # (*B, H, d, p)
        return theta, theta

    def _update(self, td, theta):
        best = self.returns(td).topk(self.elites_or(1), dim=-1).indices  # (*B, k)
        self._mean = theta.gather(-3, best[..., None, None].expand(*best.shape, *self.shape[-2:])).mean(-3)


def _elite_mean(s: SearchSettings, o: NoOptions) -> Search:
    return EliteMeanSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, elites=s.elites,
                           seed=s.seed)


ENTRY = Algorithm("elite-mean", _elite_mean)


@pytest.fixture
def registered(monkeypatch):
    """The registry with :data:`ENTRY`, for one test (monkeypatch restores it)."""
    monkeypatch.setattr(registry, "REGISTRY", MappingProxyType({**registry.REGISTRY, ENTRY.name: ENTRY}))


TARGET = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=torch.float64)
SETTINGS = dict(action_dim=3, feature_dim=2, batch_shape=(4,), rollouts=10, elites=3, init_variance=0.04, seed=2,
                dtype=torch.float64)


def one_step_td(theta):
    """One-step episodes of return ``-|theta - TARGET|^2``: ``[*B, H, 1]``."""
    r = -((theta - TARGET) ** 2).sum((-1, -2))
    return TensorDict({("next", "reward"): r[..., None, None]}, batch_size=[*r.shape, 1])


def run(search, iterations):
    for _ in range(iterations):
        search.tell(one_step_td(search.ask()))
    return search


def error(search):
    return ((search.mean - TARGET) ** 2).sum((-1, -2))


def test_a_registered_peer_is_built_by_name_and_learns(registered):
    search = make_search("elite-mean", **SETTINGS)
    assert isinstance(search, EliteMeanSearch) and search.ask().shape == (4, 10, 3, 2)
    start = error(search)  # |TARGET|^2 = 15.25
    run(search, 40)
    assert (error(search) < 0.05 * start).all(), error(search)


def test_the_base_gives_it_the_checks_and_an_exact_resume(registered):
    full = run(make_search("elite-mean", **SETTINGS), 8)
    resumed = make_search("elite-mean", **SETTINGS)
    resumed.load_state_dict(run(make_search("elite-mean", **SETTINGS), 3).state_dict())
    assert torch.equal(run(resumed, 5).mean, full.mean)
    with pytest.raises(RuntimeError, match=r"EliteMeanSearch.tell\(\) without a matching ask"):
        resumed.tell(one_step_td(torch.zeros(4, 10, 3, 2, dtype=torch.float64)))
    with pytest.raises(ValueError, match="elites k=11 must be between 1 and the number of rollouts H=10"):
        EliteMeanSearch(torch.zeros(3, 2), init_variance=0.1, rollouts=10, elites=11)
    with pytest.raises(ValueError, match="elite-mean needs a positive finite initial variance"):
        EliteMeanSearch(torch.zeros(3, 2), init_variance=0.0, rollouts=10)


def test_the_entry_does_not_outlive_its_tests():
    assert "elite-mean" not in registry.REGISTRY
    with pytest.raises(ValueError, match="unknown algorithm 'elite-mean'"):
        make_search("elite-mean", **SETTINGS)
