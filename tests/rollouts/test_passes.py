"""How a gym run's episodes are played (``envs/env_episodes.py``): common random numbers
(``common_starts``) for envs with random starts."""

import pytest
import torch
from torchrl.envs import PendulumEnv

from torch_pepper.envs import GymFactory, with_features
from torch_pepper.rollouts.env_episodes import EnvEpisodes
from torch_pepper.envs.errors import EnvSetupError

pytest.importorskip("gymnasium")  # the [gym] extra
torch.set_num_threads(1)


def episodes(rows: int, **kw) -> EnvEpisodes:
    env = with_features(GymFactory("Pendulum-v1")(num_envs=rows), "observation", max_steps=5)
    return EnvEpisodes(env, env, max_steps=5, groups=1, seed=0, **kw)


def starts(td) -> torch.Tensor:
    return td.get("observation")[..., 0, :]  # (*B, H, o): each rollout's first observation


def test_common_starts_give_an_iterations_rollouts_one_start_and_the_evaluation_fixed_ones():
    theta = torch.zeros(1, 4, 1, 4)
    common = episodes(4, common_starts=True, eval_episodes=2)
    first, second = starts(common.episode(theta))[0], starts(common.episode(theta))[0]
    assert torch.equal(first, first[:1].expand_as(first)) and not torch.equal(first, second)
    evals = [starts(common.evaluate(theta[:, 0]))[0] for _ in range(2)]  # (2, o): its two episodes
    assert torch.equal(evals[0], evals[1]) and not torch.equal(evals[0][0], evals[0][1])
    assert common.eval_seeds() == [0]
    # without them every rollout starts elsewhere
    plain = starts(episodes(4).episode(theta))[0]
    assert len({tuple(row.tolist()) for row in plain}) == 4


def test_common_starts_need_a_gymnasium_env():
    env = with_features(PendulumEnv(), "observation", max_steps=5)
    with pytest.raises(EnvSetupError, match="common starts .* Gymnasium env under torchrl's GymWrapper"):
        EnvEpisodes(env, env, max_steps=5, groups=1, seed=0, common_starts=True)
