"""Reward-side maths (``functional/rewards.py``): the safe reward scale and feature credit."""

import torch

from tests.helpers import DT
from torch_pepper import functional as F

torch.set_num_threads(1)


def test_reward_scale_is_an_exact_power_of_two_and_one_for_ordinary_rewards():
    torch.set_flush_denormal(False)  # 1e-40 is a float32 denormal: the command line flushes them in-process
    r = torch.tensor([[[1e38, 5.0]], [[1e-40, 0.0]], [[0.3, 2.0]], [[0.0, 0.0]]])  # (4 learners, 1, 2)
    f = F.reward_scale(r)
    mantissa, _ = torch.frexp(f)
    assert torch.equal(mantissa, torch.full_like(f, 0.5))  # 2^m
    top = (r * f * f).amax((-2, -1))
    assert (top[:2] >= 0.5).all() and (top[:2] < 2).all()
    assert f[2].item() == 1.0 and f[3].item() == 1.0


def test_feature_credit_spans_immediate_reward_to_episode_return():
    g = torch.Generator().manual_seed(7)
    r = torch.randn(2, 5, 6, generator=g, dtype=DT)
    one_hot = torch.eye(6, dtype=DT).expand(2, 5, 6, 6) * 3.0  # each step its own feature
    assert torch.allclose(F.feature_credit(r, one_hot), r, atol=1e-12)
    same = torch.rand(2, 5, 1, 4, generator=g, dtype=DT).expand(2, 5, 6, 4)  # one feature vector
    assert torch.allclose(F.feature_credit(r, same), r.sum(-1, keepdim=True).expand_as(r), atol=1e-12)
    phi = torch.rand(2, 5, 6, 4, generator=g, dtype=DT)
    u = phi / phi.norm(dim=-1, keepdim=True)
    loop = torch.stack([(r * (u * u[..., t : t + 1, :]).sum(-1)).sum(-1) for t in range(6)], -1)
    assert torch.allclose(F.feature_credit(r, phi), loop, atol=1e-12)
    mask = torch.ones(2, 5, 6, dtype=torch.bool)
    mask[..., 4:] = False
    # masked steps give no credit: the valid steps get what a 4-step episode gives them
    assert torch.allclose(F.feature_credit(r, phi, mask)[..., :4], F.feature_credit(r[..., :4], phi[..., :4, :]), atol=1e-12)
