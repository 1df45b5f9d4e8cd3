"""``torch-pepper gym ENV_ID``: a whole run with its files, resume, one-line mistakes, and the
MuJoCo env wrapper (specs, features without Gymnasium's info entries, rendered frames)."""

import json

import pytest
import torch

from torch_pepper.cli import main

gym = pytest.importorskip("gymnasium")  # the [gym] extra

torch.set_num_threads(1)

TINY = ["--iterations", "2", "--rollouts", "4", "--trials", "2", "--max-steps", "30", "--no-progress",
        "--logger", "none"]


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
    assert main(["gym", "NoSuchEnv-v0", "--out", str(tmp_path / "y"), *TINY]) == 1
    err = capsys.readouterr().err
    assert err.startswith("torch-pepper: the run failed: ValueError: Gymnasium cannot make 'NoSuchEnv-v0'")
    assert err.count("\n") == 1
    assert main(["gym", "Pendulum-v1", "--features", "pixels", "--out", str(tmp_path / "z")]) == 2
    assert "expected one of time, observation" in capsys.readouterr().err


def test_mujoco_env_features_leave_out_the_info_entries_and_frames_render(tmp_path):
    pytest.importorskip("mujoco")
    from torchrl.envs.utils import check_env_specs

    from torch_pepper.envs import GymFactory, with_features
    from torch_pepper.tasks.gym import draw_frames

    env = with_features(GymFactory("InvertedPendulum-v5")(num_envs=3), "observation", max_steps=20)
    check_env_specs(env)
    assert "reward_survive" in env.observation_spec.keys()  # Gymnasium's info entry, beside the state
    assert env.observation_spec["features"].shape == (3, 4 + 1)  # the 4 state dims and the constant
    env.close()
    policy = {"mean": torch.zeros(1, 1, 5), "loc": None, "scale": None, "features": "observation", "max_steps": 20}
    path = draw_frames("InvertedPendulum-v5", policy, {"final": {"return": [0.0]}}, tmp_path / "frames.png",
                       title="zero policy", frames=4)
    assert path.stat().st_size > 0
