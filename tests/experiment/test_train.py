"""``train``'s settings (``experiment/train.py``, ``experiment/train_config.py``): ``TrainConfig`` and what ``train`` refuses."""

import dataclasses

import pytest
import torch
from torchrl.envs import PendulumEnv

from tests.helpers import QUIET, strip_seconds
from torch_pepper import train
from torch_pepper.experiment import RunConfig
from torch_pepper.experiment.train_config import TrainConfig
from torch_pepper.tasks import TASKS

torch.set_num_threads(1)


def test_train_and_the_gym_command_share_their_defaults():
    """One recommended algorithm, one feature kind and the same settings, whichever way a
    user starts a gym run (train's defaults are its TrainConfig's)."""
    import dataclasses

    from torch_pepper.experiment import TrainConfig

    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    gym = TASKS["gym"].defaults
    assert defaults["algorithm"] == gym["algos"] == "pepper-adaptive"
    assert defaults["features"] == gym["features"] == "observation"
    shared = set(defaults) & set(gym)
    assert {"iterations", "rollouts", "trials", "weighting", "eval_episodes", "max_steps"} <= shared
    assert {k: defaults[k] for k in shared} == {k: gym[k] for k in shared}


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


def test_keywords_and_a_train_config_give_the_same_run():
    settings = {"iterations": 2, "rollouts": 4, "trials": 2, "max_steps": 5, "elites": 2, "weighting": "topk",
                "temperature": 1.0}
    by_keywords = train(PendulumEnv, ["pepper", "power-diagonal"], "time", **settings, **QUIET)
    config = TrainConfig(algorithm=["pepper", "power-diagonal"], features="time", **settings)
    by_config = train(PendulumEnv, config=config, **QUIET)
    assert strip_seconds(by_config) == strip_seconds(by_keywords)
    assert by_config["config"]["weighting"] == "topk" and by_config["config"]["max_steps"] == 5
    other = train(PendulumEnv, config=dataclasses.replace(config, seed=1), **QUIET)
    assert strip_seconds(other) != strip_seconds(by_keywords)  # the config is what runs


def test_a_train_config_and_keywords_at_once_are_refused():
    config = TrainConfig(max_steps=5, iterations=1)
    for positional, keywords in ((("pepper",), {}), ((None, "time"), {}), ((), {"iterations": 2})):
        with pytest.raises(ValueError, match="config= or as keywords, not both"):
            train(PendulumEnv, *positional, config=config, **keywords, **QUIET)


def test_from_run_config_takes_the_shared_settings_and_trains_extra():
    run = RunConfig(algos=["pepper", "cmaes"], trials=3, iterations=7, rollouts=6, elites=3, latent_dim=2,
                    init_variance=0.25, seed=4, device="cpu", variance_floor=1e-5, estep="old-mean",
                    checkpoint_every=0.0, weighting="topk", temperature=0.5, space="action",
                    extra={"env_id": "Pendulum-v1", "features": "time", "max_steps": 9, "eval_episodes": 2,
                           "common_starts": True})
    assert TrainConfig.from_run_config(run) == TrainConfig(
        algorithm=["pepper", "cmaes"], trials=3, iterations=7, rollouts=6, elites=3, latent_dim=2,
        init_variance=0.25, seed=4, device="cpu", variance_floor=1e-5, estep="old-mean", checkpoint_every=0.0,
        features="time", max_steps=9, weighting="topk", temperature=0.5, eval_episodes=2, common_starts=True,
        space="action")
    # what extra does not set keeps TrainConfig's default; what train does not take (env_id) is left out
    plain = TrainConfig.from_run_config(RunConfig(algos=["pepper"], trials=1, iterations=1, rollouts=4, elites=2,
                                                  latent_dim=None, init_variance=None, extra={"env_id": "X-v0"}))
    assert plain.features == TrainConfig().features and plain.max_steps is None and plain.latent_dim is None
    assert plain.algos == ["pepper"] and plain.rollouts == 4 and plain.elites == 2
