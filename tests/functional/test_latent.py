"""Pruning and growing PePPER's latent columns (``functional/latent.py``)."""

import torch

from tests.helpers import DT
from torch_pepper import functional as F

torch.set_num_threads(1)


def test_prune_and_grow_keep_the_exploration_trace():
    g = torch.Generator().manual_seed(3)
    W = torch.randn(5, 10, 4, generator=g, dtype=DT)
    W[..., 3] = 0  # one free column per learner
    D = torch.rand(5, 10, generator=g, dtype=DT) + 0.1
    trace = lambda W, D: (W * W).sum((-1, -2)) + D.sum(-1)  # noqa: E731
    which = torch.tensor([True, False, True, True, False])
    W2, D2 = F.prune_latent_column(W, D, which)
    assert torch.allclose(trace(W2, D2), trace(W, D), rtol=1e-12)
    active = lambda W: ((W * W).sum(-2) > 0).sum(-1)  # noqa: E731
    assert torch.equal(active(W2), active(W) - which.long())
    # the weakest column went
    var = (W * W).sum(-2)
    weakest = torch.where(var > 0, var, torch.inf).argmin(-1)
    assert ((W2 * W2).sum(-2)[which, weakest[which]] == 0).all()
    W3, D3 = F.grow_latent_column(W2, D2, torch.ones(5, dtype=torch.bool), 0.25, g)
    assert torch.allclose(trace(W3, D3), trace(W, D), rtol=1e-12)
    assert torch.equal(active(W3), active(W2) + 1)
