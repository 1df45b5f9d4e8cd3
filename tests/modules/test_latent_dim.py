"""The automatic latent dimension (``modules/latent_dim.py``)."""

import pytest
import torch
from tensordict import TensorDict

from tests.helpers import DT
from torch_pepper import PePPERLoss, PePPERPolicy

torch.set_num_threads(1)


def test_auto_latent_dim_recovers_a_planted_rank():
    g = torch.Generator().manual_seed(4)
    d, rank, N = 8, 2, 20_000
    W_true = torch.randn(d, rank, generator=g, dtype=DT)
    a = torch.randn(N, rank, generator=g, dtype=DT) @ W_true.T + 0.2 * torch.randn(N, d, generator=g, dtype=DT)
    td = TensorDict({"features": torch.ones(1, N, 1, 1, dtype=DT), "action": a.reshape(1, N, 1, d),
                     ("next", "reward"): torch.ones(1, N, 1, 1, dtype=DT)}, batch_size=[1, N, 1])
    pol = PePPERPolicy(action_dim=d, feature_dim=1, latent_dim="auto", init_variance=1.0, batch_shape=(1,),
                       generator=torch.Generator().manual_seed(0), dtype=DT)
    assert pol.active_latent_dims.item() == d
    loss = PePPERLoss(pol, generator=torch.Generator().manual_seed(5))
    dims = []
    for _ in range(120):
        loss.em_step(td)
        dims.append(pol.active_latent_dims.item())
    assert dims[-1] == rank and all(x == rank for x in dims[-30:])
    # the kept columns span the planted subspace
    W = pol.W.detach()[0]
    U = torch.linalg.qr(W[:, (W * W).sum(0) > 0]).Q
    U_true = torch.linalg.qr(W_true).Q
    assert (U @ U.T - U_true @ U_true.T).abs().max() < 0.02
    assert torch.allclose(pol.noise_diag[0].detach(), torch.full((d,), 0.04, dtype=DT), atol=0.01)


def test_auto_latent_dim_state_lives_in_the_policy_state_dict():
    """The cooldown is checkpointed with the policy: a reloaded copy continues identically."""
    from torch_pepper import LatentDimRule

    g = torch.Generator().manual_seed(12)
    d, N = 6, 2000
    a = torch.randn(N, 1, generator=g, dtype=DT) @ torch.randn(1, d, generator=g, dtype=DT)
    a = a + 0.2 * torch.randn(N, d, generator=g, dtype=DT)  # rank 1 plus noise
    td = TensorDict({"features": torch.ones(1, N, 1, 1, dtype=DT), "action": a.reshape(1, N, 1, d),
                     ("next", "reward"): torch.ones(1, N, 1, 1, dtype=DT)}, batch_size=[1, N, 1])
    rule = LatentDimRule(patience=3)

    def make():
        return PePPERPolicy(action_dim=d, feature_dim=1, latent_dim="auto", init_variance=1.0, batch_shape=(1,),
                            generator=torch.Generator().manual_seed(0), dtype=DT, latent_rule=rule)

    pol = make()
    assert pol.latent_adapter.rule == rule and "latent_adapter.cooldown" in pol.state_dict()
    loss = PePPERLoss(pol, generator=torch.Generator().manual_seed(5))
    loss.em_step(td)  # the first update prunes a column and starts the cooldown
    assert pol.latent_adapter.cooldown.item() == 3 and pol.active_latent_dims.item() == d - 1
    copy = make()
    copy.load_state_dict(pol.state_dict())
    assert copy.latent_adapter.cooldown.item() == 3
    copy_loss = PePPERLoss(copy, generator=torch.Generator().manual_seed(5))
    copy_loss.generator.set_state(loss.generator.get_state())
    for _ in range(8):  # the cooldown holds the next prune for 3 iterations in both
        loss.em_step(td)
        copy_loss.em_step(td)
        assert torch.equal(pol.W, copy.W) and torch.equal(pol.latent_adapter.cooldown, copy.latent_adapter.cooldown)
    assert pol.active_latent_dims.item() < d - 1
    with pytest.raises(ValueError, match="prune_share"):
        LatentDimRule(prune_share=0.9)
