"""Long runs survive interruption: a run interrupted, killed (``SIGKILL`` of the command) or
failing, resumed from its checkpoint, ends with the results of the uninterrupted run
(``seconds`` aside); what a resume refuses."""

import json
import os
import signal
import subprocess
import sys

import pytest
import torch
from torchrl.envs import PendulumEnv

from tests.helpers import (
    QUIET,
    Interrupt,
    config,
    signal_at_checkpoint,
    small_config,
    strip_seconds,
    temporaries,
)
from torch_pepper import train
from torch_pepper.experiment import RunConfig, run_task, storage
from torch_pepper.experiment.storage import TEMP_MARK, load_checkpoint
from torch_pepper.tasks import arm as arm_task
from torch_pepper.tasks import bukin as bukin_task
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)


def test_resume_of_a_finished_run_rebuilds_a_corrupt_results_json(tmp_path):
    results = run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)
    (tmp_path / "results.json").write_text('{"task": "arm", "algo')
    again = run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False, resume=True)
    assert again == results == json.loads((tmp_path / "results.json").read_text())  # seconds too


def test_resume_of_another_tasks_run_is_refused_before_anything_is_written(tmp_path):
    cfg = small_config(algos=["pepper"], iterations=2)
    bukin_task.run(RunConfig(**{**cfg.__dict__, "extra": {"temperature": 0.01}}), tmp_path, progress=False)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    (tmp_path / f"results{TEMP_MARK}x1y2z3w4.json").write_text("{")  # not even this is removed
    with pytest.raises(ValueError, match="'bukin' task, not 'arm'"):
        run_task(arm_task.make_task(), RunConfig(**storage.load_checkpoint(tmp_path)["config"]), tmp_path,
                 progress=False, resume=True)
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir() if TEMP_MARK not in p.name}
    assert after == before and temporaries(tmp_path)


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


@pytest.mark.parametrize("workers", [1, 2])
def test_killed_command_resumes_to_the_uninterrupted_result(tmp_path, workers):
    args = ["arm", "--algos", "pepper,power-diagonal", "--trials", "2", "--iterations", "80", "--rollouts", "10",
            "--elites", "5", "--latent-dim", "2", "--checkpoint-every", "0", "--no-progress", "--logger", "none",
            "--workers", str(workers)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "torch_pepper"]
    subprocess.run(cmd + args + ["--out", str(tmp_path / "full")], check=True, env=env, capture_output=True)
    proc = subprocess.Popen(cmd + args + ["--out", str(tmp_path / "cut")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # one process checkpoints the running algorithm in checkpoint.pt, a worker in its own part
    ckpt = tmp_path / "cut" / ("checkpoint.pt" if workers == 1 else "checkpoint.power-diagonal.pt")
    signal_at_checkpoint(proc, ckpt, "power-diagonal", 10, signal.SIGKILL)
    subprocess.run(cmd + ["arm", "--resume", str(tmp_path / "cut"), "--no-progress", "--logger", "none"],
                   check=True, env=env, capture_output=True)
    full = json.loads((tmp_path / "full" / "results.json").read_text())
    cut = json.loads((tmp_path / "cut" / "results.json").read_text())
    assert strip_seconds(cut) == strip_seconds(full)


def test_cmaes_resume_is_exact_at_the_arms_size(tmp_path):
    """26 joints x 19 features = 494 dims: from 300 dims on pycma's step-size rule (TPA) draws
    from numpy's global generator in every tell, beside the sampler's draws."""
    cfg = RunConfig(algos=["cmaes"], trials=2, iterations=6, rollouts=8, elites=4, latent_dim=2,
                    init_variance=0.01, checkpoint_every=0.0)
    full = run_task(make_task(), cfg, tmp_path / "full", progress=False)
    with pytest.raises(KeyboardInterrupt):
        run_task(make_task(on_iteration=Interrupt("cmaes", 5)), cfg, tmp_path / "cut", progress=False)
    assert load_checkpoint(tmp_path / "cut")["current"]["iteration"] == 4
    resumed = run_task(make_task(), cfg, tmp_path / "cut", progress=False, resume=True)
    assert strip_seconds(resumed) == strip_seconds(full)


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
