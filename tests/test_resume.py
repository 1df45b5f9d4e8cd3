"""Long runs survive interruption: a killed run resumed from its checkpoint ends with the
results of the uninterrupted run (``seconds`` aside)."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from torch_pepper.runner import RunConfig, run_task
from torch_pepper.storage import atomic_write_json, load_checkpoint
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)


def strip_seconds(results):
    results = json.loads(json.dumps(results))
    for entry in results["algorithms"].values():
        entry.pop("seconds")
    return results


def config():
    return RunConfig(algos=["pepper", "cmaes", "power-full"], trials=3, iterations=10, rollouts=8,
                     elites=4, latent_dim=2, init_variance=0.01, checkpoint_every=0.0)


class Interrupt:
    def __init__(self, algo, at):
        self.algo, self.at = algo, at

    def __call__(self, algo, iteration, search, td):
        if algo == self.algo and iteration == self.at:
            raise KeyboardInterrupt


def test_interrupted_run_resumes_to_the_uninterrupted_result(tmp_path):
    full = run_task(make_task(num_joints=5), config(), tmp_path / "full", progress=False)
    with pytest.raises(KeyboardInterrupt):
        run_task(make_task(num_joints=5, on_iteration=Interrupt("cmaes", 7)), config(), tmp_path / "cut", progress=False)
    state = load_checkpoint(tmp_path / "cut")
    assert state["current"]["algo"] == "cmaes" and state["current"]["iteration"] == 6
    assert list(state["results"]["algorithms"]) == ["pepper"]
    # results.json holds the last complete algorithm meanwhile
    assert list(json.loads((tmp_path / "cut" / "results.json").read_text())["algorithms"]) == ["pepper"]
    resumed = run_task(make_task(num_joints=5), config(), tmp_path / "cut", progress=False, resume=True)
    assert strip_seconds(resumed) == strip_seconds(full)
    other = config()
    other.iterations = 11
    with pytest.raises(ValueError, match="another configuration"):
        run_task(make_task(num_joints=5), other, tmp_path / "cut", progress=False, resume=True)


def test_killed_command_resumes_to_the_uninterrupted_result(tmp_path):
    args = ["arm", "--algos", "pepper,power-diagonal", "--trials", "2", "--iterations", "80", "--rollouts", "10",
            "--elites", "5", "--latent-dim", "2", "--checkpoint-every", "0", "--no-progress", "--logger", "none"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "torch_pepper"]
    subprocess.run(cmd + args + ["--out", str(tmp_path / "full")], check=True, env=env, capture_output=True)
    proc = subprocess.Popen(cmd + args + ["--out", str(tmp_path / "cut")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "cut" / "checkpoint.pt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if ckpt.exists():
            cur = torch.load(ckpt, weights_only=False)["current"]
            if cur and cur["algo"] == "power-diagonal" and cur["iteration"] >= 10:
                break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed: make it longer"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    subprocess.run(cmd + ["arm", "--resume", str(tmp_path / "cut"), "--no-progress", "--logger", "none"],
                   check=True, env=env, capture_output=True)
    full = json.loads((tmp_path / "full" / "results.json").read_text())
    cut = json.loads((tmp_path / "cut" / "results.json").read_text())
    assert strip_seconds(cut) == strip_seconds(full)


def test_atomic_write_keeps_the_old_file_when_interrupted(tmp_path):
    path = tmp_path / "results.json"
    atomic_write_json(path, {"a": 1})

    class Boom:
        def __float__(self):
            raise RuntimeError("interrupted while writing")

    with pytest.raises(TypeError):
        atomic_write_json(path, {"a": Boom()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert list(tmp_path.iterdir()) == [path]


class Crash(Interrupt):
    def __call__(self, algo, iteration, search, td):
        if algo == self.algo and iteration == self.at:
            raise RuntimeError("simulator died")


def test_a_failing_algorithm_leaves_its_results_so_far(tmp_path):
    with pytest.raises(RuntimeError, match="simulator died"):
        run_task(make_task(num_joints=5, on_iteration=Crash("cmaes", 4)), config(), tmp_path, progress=False)
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["error"] == "RuntimeError: simulator died"
    assert len(res["algorithms"]["pepper"]["return_mean"]) == 11 and "partial" not in res["algorithms"]["pepper"]
    cut = res["algorithms"]["cmaes"]
    assert cut["partial"] is True and cut["iterations_done"] == 3 and len(cut["return_mean"]) == 4
