"""``torch_pepper.load_policy``: a run's saved mean policy, played by ``env.rollout`` on the
env the run used, gives the run's recorded final return; and its mistakes."""

import pytest
import torch

from torch_pepper import load_policy, train

gym = pytest.importorskip("gymnasium")  # the [gym] extra
from torchrl.envs import GymEnv  # noqa: E402

torch.set_num_threads(1)

T, ITERATIONS, SEED = 30, 2, 3


def pendulum():
    return GymEnv("Pendulum-v1")


@pytest.fixture(scope="module")
def pendulum_runs(tmp_path_factory):
    """feature kind -> (run folder, results) of two algorithms on Gymnasium's Pendulum-v1."""
    runs = {}
    for features in ("observation", "time", "time+observation"):
        out = tmp_path_factory.mktemp(features.replace("+", "_"))
        runs[features] = out, train(pendulum, ["pepper", "ars"], features, iterations=ITERATIONS, rollouts=4,
                                    max_steps=T, seed=SEED, out=out, progress=False)
    return runs


@pytest.mark.parametrize("features", ["observation", "time", "time+observation"])
@pytest.mark.parametrize("algorithm", ["pepper", "ars"])
def test_the_loaded_actor_plays_the_runs_final_return(pendulum_runs, features, algorithm):
    out, res = pendulum_runs[features]
    actor = load_policy(out, algorithm)
    env = pendulum()
    # the run seeds every pass with seed + passes: one evaluation before the first update,
    # then a rollout pass and an evaluation per iteration
    assert actor.seed == SEED + 2 * ITERATIONS and actor.max_steps == T and actor.env == "Pendulum-v1"
    env.set_seed(actor.seed)
    td = env.rollout(T, actor)
    recorded = res["algorithms"][algorithm]["final"]["return"][0]
    assert td.shape == (T,) and float(td["next", "reward"].double().sum()) == pytest.approx(recorded, rel=1e-12)
    # without the saved observation statistics the same policy plays another episode
    if "observation" in features:
        actor.loc.zero_()
        actor.scale.fill_(1.0)
        env.set_seed(actor.seed)
        assert float(env.rollout(T, actor)["next", "reward"].double().sum()) != pytest.approx(recorded, rel=1e-3)


def test_the_policies_file_and_the_first_algorithm_are_the_defaults(pendulum_runs):
    out, _ = pendulum_runs["time"]
    by_file, by_folder = load_policy(out / "policies.pt"), load_policy(out, "pepper")
    assert torch.equal(by_file.theta, by_folder.theta)
    assert not torch.equal(by_file.theta, load_policy(out, "ars").theta)


def test_a_mistake_is_one_line_naming_what_to_do(pendulum_runs, tmp_path):
    out, _ = pendulum_runs["time"]
    with pytest.raises(ValueError, match=r"no policy of 'cmaes'; choose from pepper, ars$"):
        load_policy(out, "cmaes")
    with pytest.raises(ValueError, match="holds no saved policy"):
        load_policy(tmp_path)
    with pytest.raises(ValueError, match="trial must be a whole number from 0 to 0"):
        load_policy(out, trial=1)
