"""The feature transforms on a foreign torchrl env: specs, values, frozen statistics, and the
running moments they are built from."""

import pytest
import torch
from torchrl.envs import PendulumEnv
from torchrl.envs.utils import check_env_specs

from torch_pepper import GaussianTimeFeatures
from torch_pepper.envs.feature_transforms import (
    FEATURE_KINDS,
    ObservationFeatures,
    RunningMoments,
    TimeFeatures,
    feature_transform,
    find_transform,
    with_features,
)

torch.set_num_threads(1)


@pytest.mark.parametrize("kind", FEATURE_KINDS)
def test_featured_foreign_env_passes_check_env_specs(kind):
    env = with_features(PendulumEnv(), kind, max_steps=12)
    check_env_specs(env)
    td = env.rollout(12)
    p = env.observation_spec["features"].shape[-1]
    assert td["features"].shape == (12, p) and td["next", "features"].shape == (12, p)
    assert bool(td["next", "truncated"][-1]) and not td["next", "truncated"][:-1].any()  # T = 12


def test_time_features_follow_the_step_count():
    env = with_features(PendulumEnv(), "time", max_steps=20)
    td = env.rollout(20)
    basis = GaussianTimeFeatures(10, variance=(19 / 9) ** 2 / 3, spacing=19 / 9)
    assert torch.allclose(td["features"], basis(torch.arange(1, 21)), atol=1e-6)
    assert torch.allclose(td["next", "features"][:-1], td["features"][1:])
    t = TimeFeatures(50)
    assert t.num_features == 10 and t.basis.centres[-1] == pytest.approx(50.0)


def test_observation_features_normalise_with_frozen_statistics():
    env = with_features(PendulumEnv(), "observation")
    feats = find_transform(env, ObservationFeatures)
    env.set_seed(0)
    td = env.rollout(30)
    raw = feats.observations(td)
    o = raw.shape[-1]
    assert feats.num_features == o + 1
    # before any update: loc 0, scale 1, the constant 1 last
    assert torch.equal(td["features"], torch.cat([raw, torch.ones(30, 1)], -1))
    feats.update(td)
    loc, scale = raw.double().mean(0), raw.double().std(0, correction=0)
    assert torch.allclose(feats.loc.double(), loc, atol=1e-5)
    keep = scale > 1e-8  # Pendulum's constant parameters keep scale 1 and become 0
    assert torch.allclose(feats.scale.double()[keep], scale[keep], atol=1e-5)
    assert torch.equal(feats.scale[~keep], torch.ones(int((~keep).sum())))
    # the next episode is played under these statistics, unchanged while it runs
    before = (feats.loc.clone(), feats.scale.clone())
    td2 = env.rollout(30)
    assert torch.equal(feats.loc, before[0]) and torch.equal(feats.scale, before[1])
    expect = (feats.observations(td2) - before[0]) / before[1]
    assert torch.allclose(td2["features"][:, :o], expect, atol=1e-6)
    state = feats.state_dict()
    assert torch.equal(state["loc"], before[0]) and torch.equal(state["scale"], before[1])


def test_time_and_observation_features_are_concatenated():
    env = with_features(PendulumEnv(), "time+observation", max_steps=10)
    td = env.rollout(10)
    obs = find_transform(env, ObservationFeatures)
    time = find_transform(env, TimeFeatures)
    p_t = time.num_features
    assert td["features"].shape[-1] == p_t + obs.num_features
    assert torch.allclose(td["features"][:, :p_t], time.basis(torch.arange(1, 11)), atol=1e-6)
    assert torch.equal(td["features"][:, -1], torch.ones(10))


def test_running_moments_merge_batches_exactly():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 40, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 5.0, 0.1]) + 3
    mask = torch.rand(2, 40, generator=g) > 0.3
    m = RunningMoments(3, (2,))
    m.update(x[:, :15], mask[:, :15])
    m.update(x[:, 15:], mask[:, 15:])
    for b in range(2):
        kept = x[b][mask[b]]
        assert float(m.count[b]) == kept.shape[0]
        assert torch.allclose(m.mean[b], kept.mean(0), atol=1e-12)
        assert torch.allclose(m.std()[b], kept.std(0, correction=0), atol=1e-12)


def test_feature_errors_are_clear():
    with pytest.raises(ValueError, match="features must be one of"):
        feature_transform("state")
    with pytest.raises(ValueError, match="max_steps"):
        feature_transform("time")
    env = with_features(PendulumEnv(), "time", max_steps=5).append_transform(ObservationFeatures(["no_such_key"]))
    with pytest.raises(KeyError, match="no_such_key"):
        env.observation_spec
    feats = ObservationFeatures()
    with_features(PendulumEnv(), "time", max_steps=5).append_transform(feats).observation_spec
    with pytest.raises(ValueError, match="loc and scale"):
        feats.set_statistics(torch.zeros(2), torch.ones(2))
    with pytest.raises(ValueError, match="NaN"):
        RunningMoments(1).update(torch.tensor([[float("nan")]]))
