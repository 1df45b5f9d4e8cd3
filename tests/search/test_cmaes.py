"""The CMA-ES adapter over pycma (``search/cmaes.py``): improvement, independent learners,
exact resume, numpy's global generator, refused settings."""

import math

import pytest
import torch

from torch_pepper.search import CMAESSearch, make_search
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)


@pytest.mark.parametrize("s0", [0.0, -1.0, math.nan, math.inf])
def test_cmaes_refuses_a_non_positive_initial_variance(s0):
    with pytest.raises(ValueError, match="initial variance"):
        CMAESSearch(torch.zeros(2, 3, 1), init_variance=s0, rollouts=6, elites=3, seed=0)
    with pytest.raises(ValueError, match="initial variance"):
        make_search("cmaes", action_dim=3, feature_dim=1, batch_shape=(2,), rollouts=6, elites=3, init_variance=s0)


def test_cmaes_state_keeps_pycma_on_numpys_global_generator():
    import numpy as np

    from torch_pepper.search import CMAESSearch

    env = make_task().env
    a = CMAESSearch(torch.zeros(2, 26, 19), init_variance=0.01, rollouts=6, elites=3, seed=0)
    for _ in range(5):
        a.tell(env.episode(a.ask()))
    saved = _saved(a.state_dict())
    asked, means = [], []
    for _ in range(3):
        asked.append(a.ask())
        a.tell(env.episode(asked[-1]))
        means.append(a.mean)
    np.random.seed(123)  # the generator moves on before the resume
    b = CMAESSearch(torch.zeros(2, 26, 19), init_variance=0.01, rollouts=6, elites=3, seed=7)
    b.load_state_dict(torch.load(saved, weights_only=False))
    glob = np.random.randn.__self__
    assert all(es.sm.randn.__self__ is glob and es.opts["randn"].__self__ is glob for es in b.es)
    for theta, mean in zip(asked, means):  # the same draws and updates as the original
        assert torch.equal(b.ask(), theta)
        b.tell(env.episode(theta))
        assert torch.equal(b.mean, mean)


def _saved(state):
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return buf


@pytest.mark.parametrize("diagonal", [False, True])
def test_cmaes_learners_are_independent_and_leave_numpys_generator_alone(diagonal):
    """Learner b of a batch seeded s is the one learner seeded s + b (so trials split between
    processes give the same run), seed 0 is repeatable (pycma alone would take the clock),
    and the caller's numpy stream does not move."""
    import numpy as np

    from torch_pepper.search import CMAESSearch

    env = make_task(num_joints=5).env

    def final_mean(learners, seed):
        s = CMAESSearch(torch.zeros(learners, 5, 19), init_variance=0.01, rollouts=8, elites=4, seed=seed,
                        diagonal=diagonal)
        for _ in range(4):
            s.tell(env.episode(s.ask()))
        return s.mean

    np.random.seed(5)
    before = np.random.get_state()[1].copy()
    batch = final_mean(3, 0)
    assert np.array_equal(np.random.get_state()[1], before)
    assert torch.equal(batch[:1], final_mean(1, 0)) and torch.equal(batch[1:], final_mean(2, 1))
    assert torch.equal(final_mean(1, 0), batch[:1]) and not torch.equal(batch[0], batch[1])


def test_a_cmaes_checkpoint_from_before_its_own_streams_is_refused_in_one_line():
    from torch_pepper.search import CMAESSearch

    s = CMAESSearch(torch.zeros(1, 2, 1), init_variance=0.1, rollouts=4, elites=2, seed=1)
    old = {k: v for k, v in s.state_dict().items() if k != "streams"}
    with pytest.raises(ValueError, match="older torch_pepper.*start a new run"):
        s.load_state_dict(old)


def test_cmaes_adapter_calls_pycma_and_improves():
    import cma

    env = make_task(num_joints=5).env
    search = CMAESSearch(torch.zeros(2, 5, 19), init_variance=0.01, rollouts=12, elites=6, seed=3)
    assert all(isinstance(es, cma.CMAEvolutionStrategy) for es in search.es)
    first = env.episode(search.mean.unsqueeze(-3))["next", "reward"].sum((-3, -2, -1))
    for _ in range(30):
        search.tell(env.episode(search.ask()))
    assert all(es.countiter == 30 for es in search.es)
    last = env.episode(search.mean.unsqueeze(-3))["next", "reward"].sum((-3, -2, -1))
    assert (last > first + 2.0).all()
    # every stopping tolerance is off: it would run on
    assert not any(es.stop() for es in search.es)
