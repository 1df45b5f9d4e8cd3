"""``torch_pepper.train`` on foreign envs: learning, every algorithm, signed rewards, the
observation statistics."""

import pytest
import torch
from torchrl.envs import PendulumEnv

from tests.helpers import QUIET
from torch_pepper import train
from torch_pepper.names import ALGORITHMS

torch.set_num_threads(1)


def hanging_pendulum():
    """Gymnasium's Pendulum-v1 from a fixed start, hanging down and at rest: a swing-up that an
    open-loop movement can learn (Pendulum's own start is random)."""
    gym = pytest.importorskip("gymnasium")
    import numpy as np
    from torchrl.envs import GymWrapper

    class HangingStart(gym.Wrapper):
        def reset(self, **kwargs):
            self.env.reset(**kwargs)
            self.env.unwrapped.state = np.array([np.pi, 0.0])
            return self.env.unwrapped._get_obs(), {}

    return GymWrapper(HangingStart(gym.make("Pendulum-v1")))


def test_train_learns_a_swing_up_on_gymnasium_pendulum():
    res = train(hanging_pendulum, "pepper", "time", iterations=12, rollouts=10, trials=2, max_steps=100, **QUIET)
    entry = res["algorithms"]["pepper"]
    assert len(entry["return_mean"]) == 13 and res["config"]["weighting"] == "reps"
    first, last = entry["return_mean"][0], entry["return_mean"][-1]
    # hanging still costs ~ pi^2 per step (about -990 over 100 steps); the learnt swing-up
    # halves the distance to upright on average: a broken or sign-flipped update stays put
    assert first < -900 and last > first + 200, entry["return_mean"]
    assert all(r > first for r in entry["final"]["return"])


def test_every_algorithm_runs_on_a_foreign_torchrl_env_with_signed_rewards():
    res = train(PendulumEnv, list(ALGORITHMS), "time+observation", iterations=2, rollouts=6, trials=2,
                max_steps=20, **QUIET)
    assert list(res["algorithms"]) == list(ALGORITHMS)
    for name, entry in res["algorithms"].items():
        assert len(entry["return_mean"]) == 3, name
        assert all(r < 0 for r in entry["return_mean"]), name  # Pendulum's rewards are costs
        assert torch.isfinite(torch.tensor(entry["return_mean"])).all(), name
        assert entry["length_mean"] == [20.0] * 3, name


def test_the_observation_statistics_are_each_learners_and_restart_per_algorithm(tmp_path):
    res = train(PendulumEnv, ["pepper", "pepper-isotropic"], "observation", iterations=2, rollouts=4, trials=2,
                max_steps=10, out=tmp_path, **QUIET)
    policies = torch.load(tmp_path / "policies.pt")
    loc = policies["pepper"]["loc"]
    assert loc.shape[0] == 2 and not torch.equal(loc[0], loc[1])  # each trial saw its own states
    assert res["config"]["space"] == "parameter"
    # the second algorithm starts from fresh statistics: its first rollouts equal pepper's
    # (same seeds, same zero mean, same initial draws of the exploration's noise)
    assert res["algorithms"]["pepper"]["return_mean"][0] == res["algorithms"]["pepper-isotropic"]["return_mean"][0]
