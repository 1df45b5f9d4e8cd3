"""Whole Gymnasium runs: ``torch-pepper gym ENV_ID`` with its files, resume, play and
one-line mistakes; the evaluation's mean over its episodes; a killed MuJoCo run resumed."""

import json
import sys

import pytest
import torch

from tests.helpers import strip_seconds
from torch_pepper import load_policy, train
from torch_pepper.cli import main
from torch_pepper.envs import GymFactory
from torch_pepper.experiment.storage import load_checkpoint

torch.set_num_threads(1)
gym = pytest.importorskip("gymnasium")  # the [gym] extra


def test_gym_run_with_observation_features_resumes_to_the_uninterrupted_result(tmp_path):
    """The features read each pass's first observation: every pass starts from a reset of every
    copy of the vector env, whatever the pass before left in it (the resumed run never played it)."""
    pytest.importorskip("mujoco")
    from tests.helpers import killed_while_publishing
    from torch_pepper import train
    from torch_pepper.envs import GymFactory

    def run(out, resume=False):
        return train(GymFactory("InvertedPendulum-v5"), "pepper-adaptive", "observation", iterations=4, rollouts=4,
                     elites=2, trials=2, out=out, progress=False, checkpoint_every=0.0, resume=resume)

    full = run(tmp_path / "full")
    killed_while_publishing("checkpoint.pt", 3, lambda: run(tmp_path / "cut"))  # iterations 0, 1, then dies
    assert load_checkpoint(tmp_path / "cut")["current"]["iteration"] == 1
    assert strip_seconds(run(tmp_path / "cut", resume=True)) == strip_seconds(full)


TINY = ["--iterations", "2", "--rollouts", "4", "--trials", "2", "--max-steps", "30", "--no-progress",
        "--logger", "none"]


class ScalarActionEnv(gym.Env):
    """A point drifting by its one action, a Box of shape ``()``: reward ``-|x|_1``."""

    def __init__(self):
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(), dtype="float32")
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype="float32")

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1.0, 1.0, 2).astype("float32")
        return self.x, {}

    def step(self, action):
        self.x = (self.x + 0.1 * float(action)).astype("float32")
        return self.x, -float(abs(self.x).sum()), False, False, {}


@pytest.fixture(scope="module")
def scalar_env():
    """The id of :class:`ScalarActionEnv` with a time limit of 10 steps, and of one without."""
    ids = {"limited": "TorchPepperTest/ScalarAction-v0", "unlimited": "TorchPepperTest/ScalarActionNoLimit-v0"}
    gym.register(ids["limited"], entry_point=ScalarActionEnv, max_episode_steps=10)
    gym.register(ids["unlimited"], entry_point=ScalarActionEnv)
    yield ids
    for env_id in ids.values():
        gym.registry.pop(env_id)


def test_gym_command_writes_results_curves_and_policies(tmp_path, capsys):
    out = tmp_path / "pendulum"
    assert main(["gym", "Pendulum-v1", "--features", "time+observation", "--algos", "pepper,cmaes",
                 "--out", str(out), *TINY]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["task"] == "gym" and res["config"]["env_id"] == res["config"]["env"] == "Pendulum-v1"
    assert res["config"]["max_steps"] == 30 and res["config"]["space"] == "parameter"
    for name in ("pepper", "cmaes"):
        assert len(res["algorithms"][name]["return_mean"]) == 3
    assert (out / "curves.png").stat().st_size > 0
    policies = torch.load(out / "policies.pt")
    assert policies["pepper"]["mean"].shape == (2, 1, res["config"]["feature_dim"])
    # resuming the finished run changes no number
    assert main(["gym", "--resume", str(out), "--no-progress", "--logger", "none"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["algorithms"]["pepper"]["return_mean"] == res["algorithms"]["pepper"]["return_mean"]
    # another env id on resume is refused, in one line
    capsys.readouterr()
    assert main(["gym", "InvertedPendulum-v5", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Pendulum-v1" in err


def test_gym_mistakes_end_in_one_line(tmp_path, capsys):
    assert main(["gym", "--out", str(tmp_path / "x")]) == 2
    assert "needs ENV_ID" in capsys.readouterr().err
    assert main(["play", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"torch-pepper: {tmp_path} holds no saved policy") and err.count("\n") == 1, err
    assert main(["gym", "Pendulum-v1", "--features", "pixels", "--out", str(tmp_path / "z")]) == 2
    assert "expected one of time, observation" in capsys.readouterr().err


def test_frames_and_play_replay_the_best_trials_final_episode(tmp_path, capsys):
    pytest.importorskip("mujoco")
    from PIL import Image

    from torch_pepper import load_policy
    from torch_pepper.playback.play import play_episodes
    from torch_pepper.tasks.gym import draw_frames

    out = tmp_path / "pendulum"
    assert main(["gym", "InvertedPendulum-v5", "--algos", "pepper", *TINY, "--out", str(out)]) == 0
    final = json.loads((out / "results.json").read_text())["algorithms"]["pepper"]["final"]
    actor = load_policy(out)
    best, length = final["return"][actor.trial], int(final["length"][actor.trial])
    assert best == max(final["return"])
    (episode,) = play_episodes(actor.env, actor, episodes=1, seed=actor.seed, frames_at={0, 3})
    assert episode.total == best and sorted(episode.frames) == [0, 3] and episode.frames[0].shape[-1] == 3
    draw_frames(actor, tmp_path / "frames.png", title="InvertedPendulum-v5: pepper", frames=4)
    assert Image.open(tmp_path / "frames.png").size[0] > 4 * 300  # four frames side by side
    capsys.readouterr()
    assert main(["play", str(out), "--episodes", "2", "--render"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"episode 1 (seed {actor.seed}): return {best:.6g} over {length} steps", lines
    assert lines[1].startswith(f"episode 2 (seed {actor.seed + 1}): return ")
    assert lines[2].startswith("mean return over 2 episodes: ") and lines[3] == f"frames in {out / 'play.gif'}"
    assert Image.open(out / "play.gif").n_frames > length  # every step of both episodes


def test_a_zero_dimensional_action_is_one_action_dim(tmp_path, scalar_env):
    out = tmp_path / "scalar"
    assert main(["gym", scalar_env["limited"], "--algos", "pepper", "--iterations", "2", "--rollouts", "4",
                 "--trials", "2", "--no-progress", "--logger", "none", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["algorithms"]["pepper"]["return_mean"]) == 3 and res["config"]["latent_dim"] == 1
    assert torch.load(out / "policies.pt")["pepper"]["mean"].shape == (2, 1, 3)  # d = 1; the 2 states and 1


@pytest.mark.parametrize("env, features, named", [
    ("NoSuchEnv-v0", "observation", "torch-pepper: Gymnasium cannot make 'NoSuchEnv-v0'"),
    ("CartPole-v1", "observation", "torch-pepper: train needs continuous actions; CartPole-v1 has OneHot actions"),
    ("unlimited", "time", "torch-pepper: the env has no time limit of its own, and an episode of zero actions did "
     "not end within 10000 steps: give --max-steps T (the episode"),
    ("unlimited", "observation", "torch-pepper: the env has no time limit of its own: give --max-steps T (the"),
])
def test_an_env_the_run_cannot_use_is_a_usage_error_that_leaves_nothing(tmp_path, capsys, scalar_env, env, features,
                                                                        named):
    env_id = scalar_env.get(env, env)
    out = tmp_path / "runs" / "gym"  # with the default csv logger
    assert main(["gym", env_id, "--features", features, "--iterations", "1", "--rollouts", "2", "--no-progress",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(named) and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


class FixedLengthEnv(gym.Env):
    """A point drifting by its action that ends every episode after 7 steps by itself, with no
    time limit declared: reward ``-|x|_1``."""

    def __init__(self):
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype="float32")
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype="float32")

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = self.np_random.uniform(-1.0, 1.0, 2).astype("float32"), 0
        return self.x, {}

    def step(self, action):
        self.x, self.t = (self.x + 0.1 * action).astype("float32"), self.t + 1
        return self.x, -float(abs(self.x).sum()), self.t == 7, False, {}


def test_time_features_take_the_episode_length_of_an_env_without_a_time_limit_from_a_probe():
    from torchrl.envs import GymEnv

    from torch_pepper import train

    gym.register("TorchPepperTest/FixedLength-v0", entry_point=FixedLengthEnv)
    try:
        with pytest.warns(UserWarning, match="an episode of zero actions ended after 7 steps"):
            res = train(lambda: GymEnv("TorchPepperTest/FixedLength-v0"), "pepper", "time", iterations=1,
                        rollouts=2, progress=False)
    finally:
        gym.registry.pop("TorchPepperTest/FixedLength-v0")
    assert res["config"]["max_steps"] == 7 and res["config"]["feature_dim"] == 7
    assert res["algorithms"]["pepper"]["final"]["length"] == [7.0]


def test_the_evaluation_is_the_mean_over_its_episodes(tmp_path):
    from torch_pepper.playback.play import play_episodes

    res = train(GymFactory("Pendulum-v1"), "pepper", "observation", iterations=2, rollouts=4, max_steps=20,
                eval_episodes=3, out=tmp_path, progress=False)
    actor = load_policy(tmp_path)
    played = play_episodes("Pendulum-v1", actor, episodes=3, seed=actor.seed)
    assert len({e.total for e in played}) == 3  # three different starts
    mean = sum(e.total for e in played) / 3
    assert res["algorithms"]["pepper"]["final"]["return"][0] == pytest.approx(mean, rel=1e-12)
    assert res["config"]["eval_episodes"] == 3


def test_rollouts_in_worker_processes_give_one_processs_run_and_resume_it(tmp_path):
    """train(workers=2): each worker keeps its copies of the env and plays its block of every
    iteration's rollouts, seeded as the same rows of one env: the results of one process,
    with InvertedPendulum's early ends; a run cut in one process resumes in two."""
    pytest.importorskip("mujoco")
    from tests.helpers import killed_while_publishing

    def run(out, resume=False, **where):
        return train(GymFactory("InvertedPendulum-v5"), ["pepper-adaptive", "cmaes"], "observation", iterations=3,
                     rollouts=5, trials=2, out=out, progress=False, checkpoint_every=0.0, resume=resume, **where)

    full = run(tmp_path / "full")
    assert strip_seconds(run(tmp_path / "two", workers=2)) == strip_seconds(full)  # 10 rows: blocks of 5
    assert strip_seconds(run(tmp_path / "three", workers=3)) == strip_seconds(full)  # blocks of 4, 4, 2
    killed_while_publishing("checkpoint.pt", 3, lambda: run(tmp_path / "cut"))
    assert strip_seconds(run(tmp_path / "cut", resume=True, workers=2)) == strip_seconds(full)


def test_workers_need_a_make_env_they_can_build(tmp_path):
    with pytest.raises(ValueError, match="does not pickle"):
        train(lambda num_envs: GymFactory("Pendulum-v1")(num_envs), workers=2, iterations=1, progress=False)
    with pytest.raises(ValueError, match="takes num_envs"):
        train(lambda: GymFactory("Pendulum-v1")(), workers=2, iterations=1, progress=False)
    with pytest.raises(ValueError, match="workers must be a whole number"):
        train(GymFactory("Pendulum-v1"), workers=0, iterations=1, progress=False)


PLUGIN = '''
import gymnasium as gym
import numpy as np


class Drift(gym.Env):
    """A point drifting by its action; no render modes, no render_mode argument."""

    def __init__(self):
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        return self.x, {}

    def step(self, action):
        self.x = (self.x + 0.1 * float(action[0])).astype(np.float32)
        return self.x, -float(abs(self.x).sum()), False, False, {}


gym.register("TorchPepperPlugin/Drift-v0", entry_point=Drift, max_episode_steps=10)
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A module ``tp_test_plugin`` that registers ``TorchPepperPlugin/Drift-v0`` when imported."""
    folder = tmp_path / "plugin"
    folder.mkdir()
    (folder / "tp_test_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(folder))
    yield "TorchPepperPlugin/Drift-v0"
    gym.registry.pop("TorchPepperPlugin/Drift-v0", None)
    sys.modules.pop("tp_test_plugin", None)


def test_an_env_a_package_registers_on_import_runs_as_module_colon_id_without_frames(tmp_path, plugin, capsys,
                                                                                       recwarn):
    args = ["--iterations", "2", "--rollouts", "4", "--trials", "2", "--no-progress", "--logger", "none"]
    assert main(["gym", plugin, *args, "--out", str(tmp_path / "bare")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Namespace TorchPepperPlugin not found" in err
    assert f"give MODULE:{plugin}: Gymnasium imports MODULE first." in err
    env_id, out = f"tp_test_plugin:{plugin}", tmp_path / "drift"
    assert main(["gym", env_id, *args, "--out", str(out)]) == 0
    assert capsys.readouterr().err == f"torch-pepper: no frames.png: {env_id} does not render rgb_array frames\n"
    assert not (out / "frames.png").exists()
    assert not [w for w in recwarn if "render" in str(w.message)]  # Gymnasium's render-mode warnings
    assert load_policy(out, "pepper-adaptive").env == env_id  # what a later process can build
    assert main(["play", str(out), "--render"]) == 2
    assert capsys.readouterr().err == f"torch-pepper: {env_id} does not render rgb_array frames\n"
