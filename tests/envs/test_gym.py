"""The Gymnasium env wrapper (``envs/gym.py``) on MuJoCo envs."""

import pytest
import torch

gym = pytest.importorskip("gymnasium")  # the [gym] extra
torch.set_num_threads(1)


def test_mujoco_env_features_leave_out_the_info_entries(tmp_path):
    pytest.importorskip("mujoco")
    from torchrl.envs.utils import check_env_specs

    from torch_pepper.envs import GymFactory, with_features

    env = with_features(GymFactory("InvertedPendulum-v5")(num_envs=3), "observation", max_steps=20)
    check_env_specs(env)
    assert "reward_survive" in env.observation_spec.keys()  # Gymnasium's info entry, beside the state
    assert env.observation_spec["features"].shape == (3, 4 + 1)  # the 4 state dims and the constant
    env.close()
