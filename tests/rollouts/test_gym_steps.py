"""The step loop on Gymnasium's vector env past torchrl's wrapper (``envs/gym_steps.py``):
bit for bit torchrl's loop, and taken only where it can be."""

import pytest
import torch
from torchrl.envs import PendulumEnv, RewardScaling, StepCounter, TransformedEnv

from torch_pepper.envs import GymFactory, with_features
from torch_pepper.rollouts.setup import FeaturedEnvPlayers
from torch_pepper.rollouts.gym_steps import direct_steps
from torch_pepper.rollouts.passes import Pass

pytest.importorskip("gymnasium")  # the [gym] extra
torch.set_num_threads(1)


def play_passes(env_id: str, features: str, T: int, common_starts: bool, direct: bool, m: int = 4) -> list:
    """Three passes of ``m`` rows (the second with a padded row) on one player."""
    transform = dict(max_steps=T if "time" in features else None, num_features=None, observation_keys=None)
    player = FeaturedEnvPlayers(GymFactory(env_id), features, transform, T, common_starts)(m)
    assert player.direct is not None  # GymFactory's envs take the direct loop
    if not direct:
        player.direct = None
    g = torch.Generator().manual_seed(1)
    d, p = player.env.action_spec.shape[-1], player.env.observation_spec["features"].shape[-1]
    obs, out = player.observation, []
    for k in range(3):
        theta = 0.3 * torch.randn(m, d, p, dtype=torch.float64, generator=g)
        loc = None if obs is None else 0.1 * torch.randn(m, obs.obs_dim, dtype=torch.float64, generator=g)
        scale = None if obs is None else 0.5 + torch.rand(m, obs.obs_dim, dtype=torch.float64, generator=g)
        out.append(player(Pass(theta, loc, scale, m - (k == 1), [7 + k + i for i in range(m)], 10 * k)))
    player.close()
    return out


@pytest.mark.parametrize("env_id, features, T, common_starts", [
    ("Pendulum-v1", "time", 200, False),  # truncated by Gymnasium's time limit
    ("Pendulum-v1", "time+observation", 200, True),
    ("InvertedPendulum-v5", "observation", 300, False),  # episodes that end early, and reset within a pass
    ("InvertedPendulum-v5", "time+observation", 300, True),
])
def test_direct_passes_equal_torchrls_step_loop_bit_for_bit(env_id, features, T, common_starts):
    if env_id.endswith("-v5"):
        pytest.importorskip("mujoco")
    direct = play_passes(env_id, features, T, common_starts, direct=True)
    plain = play_passes(env_id, features, T, common_starts, direct=False)
    ended_early = False
    for a, b in zip(direct, plain):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert a.get(key).dtype == b.get(key).dtype and torch.equal(a.get(key), b.get(key)), key
        done = a.get(("next", "done"))[..., 0]  # (n, T)
        ended_early |= bool(done[:, : T // 2].any())
    assert ended_early == env_id.startswith("Inverted")  # the reset within a pass was exercised


def test_direct_steps_are_taken_only_for_envs_they_replay():
    T = 20
    gym_env = GymFactory("Pendulum-v1")(num_envs=2)
    assert direct_steps(with_features(gym_env, "time", max_steps=T), T) is not None
    # a torchrl env, an extra transform, a counter that truncates inside the pass: torchrl's loop
    assert direct_steps(with_features(PendulumEnv(), "time", max_steps=T), T) is None
    for unwrap in (True, False):  # the transform joins the wrapper's, or wraps it
        scaled = TransformedEnv(gym_env, RewardScaling(0.0, 2.0), auto_unwrap=unwrap)
        assert direct_steps(with_features(scaled, "observation"), T) is None
    assert direct_steps(with_features(TransformedEnv(gym_env, StepCounter(5), auto_unwrap=False), "observation"), T) is None
    assert direct_steps(with_features(gym_env, "time", max_steps=T // 2), T) is None
    assert direct_steps(with_features(GymFactory("Pendulum-v1")(), "observation"), T) is not None  # one copy
