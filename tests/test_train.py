"""torch_pepper.train on foreign envs: learning, every algorithm, signed rewards, resume, the
parameter-space update, and the mistakes a user can make."""

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import PendulumEnv

from torch_pepper import PePPERLoss, PePPERPolicy, PoWERLoss, PoWERPolicy, train
from torch_pepper.names import ALGORITHMS
from torch_pepper.modules.policies import THETA_KEY

torch.set_num_threads(1)

QUIET = dict(progress=False, logger=None)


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


class FlakyPendulum(PendulumEnv):
    """PendulumEnv whose resets fail after a set number (a simulator that dies mid-run)."""

    resets_left = None
    resets = 0

    def _reset(self, tensordict=None, **kwargs):
        FlakyPendulum.resets += 1
        if FlakyPendulum.resets_left is not None:
            FlakyPendulum.resets_left -= 1
            if FlakyPendulum.resets_left < 0:
                raise RuntimeError("the simulator died")
        return super()._reset(tensordict, **kwargs)


def test_a_resumed_train_equals_an_uninterrupted_one(tmp_path):
    settings = dict(algorithm=["pepper", "cmaes"], features="observation", iterations=4, rollouts=4, trials=2,
                    max_steps=15, checkpoint_every=0, **QUIET)
    FlakyPendulum.resets_left, FlakyPendulum.resets = None, 0
    full = train(FlakyPendulum, out=tmp_path / "full", **settings)
    FlakyPendulum.resets_left = int(0.75 * FlakyPendulum.resets)  # dies during the second algorithm
    with pytest.raises(RuntimeError, match="the simulator died"):
        train(FlakyPendulum, out=tmp_path / "cut", **settings)
    broken = json.loads((tmp_path / "cut" / "results.json").read_text())
    assert broken["algorithms"]["cmaes"]["partial"] and "pepper" in broken["algorithms"]
    FlakyPendulum.resets_left = None
    resumed = train(FlakyPendulum, out=tmp_path / "cut", resume=True, **settings)
    for name in ("pepper", "cmaes"):
        a, b = full["algorithms"][name], resumed["algorithms"][name]
        assert a["return_mean"] == b["return_mean"] and a["final"] == b["final"], name
    saved = [torch.load(tmp_path / f / "policies.pt") for f in ("full", "cut")]
    assert torch.equal(saved[0]["pepper"]["mean"], saved[1]["pepper"]["mean"])
    assert torch.equal(saved[0]["pepper"]["loc"], saved[1]["pepper"]["loc"])  # the statistics too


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


def test_parameter_space_mean_is_the_weighted_mean_of_the_rollouts_theta():
    g = torch.Generator().manual_seed(0)
    H, T, d, p = 6, 7, 3, 4
    theta = torch.randn(H, d, p, generator=g, dtype=torch.float64)
    phi = torch.randn(H, T, p, generator=g, dtype=torch.float64)  # every rollout its own states
    td = TensorDict({"features": phi, "action": (theta.unsqueeze(1) @ phi.unsqueeze(-1)).squeeze(-1),
                     ("next", "reward"): -torch.rand(H, T, 1, generator=g, dtype=torch.float64),
                     THETA_KEY: theta.unsqueeze(1).expand(H, T, d, p)}, batch_size=[H, T])
    for make in (lambda: PePPERPolicy(action_dim=d, feature_dim=p, latent_dim=2, dtype=torch.float64),
                 lambda: PoWERPolicy(action_dim=d, feature_dim=p, covariance="diagonal", dtype=torch.float64)):
        loss_cls = PePPERLoss if isinstance(make(), PePPERPolicy) else PoWERLoss
        policy = make()
        loss = loss_cls(policy, weighting="reps", space="parameter")
        batch = loss.prepare(td)
        w, picked = batch.rollout_weight, batch.theta  # the 6 rollouts' REPS weights and Theta, ranked
        assert torch.equal(picked.sort(0).values, theta.sort(0).values)
        loss.em_step(td)
        expected = (w[:, None, None] * picked).sum(0) / w.sum()
        assert torch.allclose(policy.M, expected, atol=1e-10)
        # the action-space mean of the same batch is a matrix-weighted average: another point
        action = make()
        loss_cls(action, weighting="reps").em_step(td)
        assert (action.M - expected).abs().max() > 1e-3
    with pytest.raises(KeyError, match="exploration"):
        PePPERLoss(PePPERPolicy(action_dim=d, feature_dim=p, latent_dim=1, dtype=torch.float64), weighting="reps",
                   space="parameter").em_step(td.exclude(THETA_KEY))


def test_train_refuses_what_it_cannot_run():
    with pytest.raises(ValueError, match="features must be one of"):
        train(PendulumEnv, features="pixels", **QUIET)
    with pytest.raises(ValueError, match="max_steps"):
        train(PendulumEnv, features="observation", iterations=1, **QUIET)  # no time limit of its own
    with pytest.raises(TypeError, match="EnvBase"):
        train(lambda: "not an env", max_steps=5, **QUIET)
    with pytest.raises(ValueError, match="temperature"):
        train(PendulumEnv, max_steps=5, temperature=1.0, **QUIET)
    with pytest.raises(ValueError, match="latent_dim"):
        train(PendulumEnv, max_steps=5, latent_dim=3, iterations=1, **QUIET)
    with pytest.raises(ValueError, match="unknown algorithm"):
        train(PendulumEnv, "ppo", max_steps=5, iterations=1, **QUIET)
