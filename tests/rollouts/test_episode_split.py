"""``split_episodes`` (``envs/episode_split.py``): rows of several episodes made one per row."""

import pytest
import torch
from tensordict import TensorDict

from tests.helpers import collect, small_policy
from torch_pepper import (
    PePPERLoss,
)
from torch_pepper.rollouts.episode_split import split_episodes

torch.set_num_threads(1)


def test_concatenated_episodes_are_refused_and_split_episodes_makes_them_learnable():
    pol, other = small_policy(), small_policy()
    (td,) = collect(pol, frames=2 * 3 * 10)  # two whole 5-step episodes per row
    with pytest.raises(ValueError, match="more than one complete episode.*split_episodes"):
        PePPERLoss(pol, elites=2).em_step(td)
    split = split_episodes(td)
    assert split.batch_size == torch.Size([2, 6, 5]) and split["mask"].all()
    PePPERLoss(pol, elites=2).em_step(split)
    # the same update as the two halves side by side: the first episodes, then the second ones
    PePPERLoss(other, elites=2).em_step(torch.cat([td[..., :5], td[..., 5:]], dim=1))
    for (k, p), (_, q) in zip(pol.named_parameters(), other.named_parameters()):
        assert torch.equal(p, q), k


def test_split_episodes_keeps_whole_episodes_one_per_row():
    # learner 0: rows with episodes (2 done, 3 done, 1 cut) and (6, the row's only one);
    # learner 1: (1 done, 4 done, 1 done) and (2 done, 4 cut)
    init = torch.tensor([[[1, 0, 1, 0, 0, 1], [1, 0, 0, 0, 0, 0]],
                         [[1, 1, 0, 0, 0, 1], [1, 0, 1, 0, 0, 0]]], dtype=torch.bool)
    done = torch.tensor([[[0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0]],
                         [[1, 0, 0, 0, 1, 1], [0, 1, 0, 0, 0, 0]]], dtype=torch.bool)
    x = torch.arange(24.0).reshape(2, 2, 6)
    td = TensorDict({"is_init": init.unsqueeze(-1), ("next", "done"): done.unsqueeze(-1), "x": x}, [2, 2, 6])
    out = split_episodes(td)
    # H' = min(3, 4) complete episodes, by start step then row; T' = 6 (learner 0's row 1)
    assert out.batch_size == torch.Size([2, 3, 6])
    assert out["x"][0].tolist() == [[0, 1, 1, 1, 1, 1], [6, 7, 8, 9, 10, 11], [2, 3, 4, 4, 4, 4]]
    assert out["x"][1].tolist() == [[12, 12, 12, 12, 12, 12], [18, 19, 19, 19, 19, 19], [13, 14, 15, 16, 16, 16]]
    lengths = out["mask"].sum(-1)
    assert lengths.tolist() == [[2, 6, 3], [1, 2, 4]]
    last = torch.arange(6) == lengths.unsqueeze(-1) - 1
    ended = torch.tensor([[True, False, True], [True, True, True]])  # the row's only episode has no done
    assert torch.equal(out["next", "done"].squeeze(-1), ~out["mask"] | (last & ended.unsqueeze(-1)))
    assert out["is_init"].squeeze(-1)[..., 0].all() and not out["is_init"].squeeze(-1)[..., 1:].any()
    with pytest.raises(ValueError, match="is_init"):
        split_episodes(td[..., 1:])
