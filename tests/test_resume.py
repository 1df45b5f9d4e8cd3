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

from torch_pepper.experiment import IterationHook, RunConfig, run_task
from torch_pepper.experiment.storage import atomic_write_json, load_checkpoint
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


class Interrupt(IterationHook):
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
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            state = torch.load(ckpt, weights_only=False)
        except (FileNotFoundError, EOFError, RuntimeError):
            state = None
        cur = state and state.get("current", state)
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


def test_gym_run_with_observation_features_resumes_to_the_uninterrupted_result(tmp_path):
    """The features read each pass's first observation: every pass starts from a reset of every
    copy of the vector env, whatever the pass before left in it (the resumed run never played it)."""
    pytest.importorskip("mujoco")
    from test_faults import killed_while_publishing
    from torch_pepper import train
    from torch_pepper.envs import GymFactory

    def run(out, resume=False):
        return train(GymFactory("InvertedPendulum-v5"), "pepper-adaptive", "observation", iterations=4, rollouts=4,
                     elites=2, trials=2, out=out, progress=False, checkpoint_every=0.0, resume=resume)

    full = run(tmp_path / "full")
    killed_while_publishing("checkpoint.pt", 3, lambda: run(tmp_path / "cut"))  # iterations 0, 1, then dies
    assert load_checkpoint(tmp_path / "cut")["current"]["iteration"] == 1
    assert strip_seconds(run(tmp_path / "cut", resume=True)) == strip_seconds(full)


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


def test_cmaes_state_keeps_pycma_on_numpys_global_generator():
    import numpy as np

    from torch_pepper.search import CMAESSearch

    env = make_task().env
    a = CMAESSearch(torch.zeros(2, 26, 19), init_variance=0.01, rollouts=6, elites=3, seed=0)
    for _ in range(5):
        a.tell(env.episode(a.ask()))
    saved = _saved(a.state_dict())
    asked, means = [], []
    for _ in range(3):
        asked.append(a.ask())
        a.tell(env.episode(asked[-1]))
        means.append(a.mean)
    np.random.seed(123)  # the generator moves on before the resume
    b = CMAESSearch(torch.zeros(2, 26, 19), init_variance=0.01, rollouts=6, elites=3, seed=7)
    b.load_state_dict(torch.load(saved, weights_only=False))
    glob = np.random.randn.__self__
    assert all(es.sm.randn.__self__ is glob and es.opts["randn"].__self__ is glob for es in b.es)
    for theta, mean in zip(asked, means):  # the same draws and updates as the original
        assert torch.equal(b.ask(), theta)
        b.tell(env.episode(theta))
        assert torch.equal(b.mean, mean)


def _saved(state):
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return buf


def test_atomic_write_keeps_the_old_file_when_interrupted(tmp_path):
    path = tmp_path / "results.json"
    atomic_write_json(path, {"a": 1})

    with pytest.raises(TypeError):  # json.dump fails half-way: an object it cannot write
        atomic_write_json(path, {"a": 2, "b": object()})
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


@pytest.mark.parametrize("diagonal", [False, True])
def test_cmaes_learners_are_independent_and_leave_numpys_generator_alone(diagonal):
    """Learner b of a batch seeded s is the one learner seeded s + b (so trials split between
    processes give the same run), seed 0 is repeatable (pycma alone would take the clock),
    and the caller's numpy stream does not move."""
    import numpy as np

    from torch_pepper.search import CMAESSearch

    env = make_task(num_joints=5).env

    def final_mean(learners, seed):
        s = CMAESSearch(torch.zeros(learners, 5, 19), init_variance=0.01, rollouts=8, elites=4, seed=seed,
                        diagonal=diagonal)
        for _ in range(4):
            s.tell(env.episode(s.ask()))
        return s.mean

    np.random.seed(5)
    before = np.random.get_state()[1].copy()
    batch = final_mean(3, 0)
    assert np.array_equal(np.random.get_state()[1], before)
    assert torch.equal(batch[:1], final_mean(1, 0)) and torch.equal(batch[1:], final_mean(2, 1))
    assert torch.equal(final_mean(1, 0), batch[:1]) and not torch.equal(batch[0], batch[1])


def test_a_cmaes_checkpoint_from_before_its_own_streams_is_refused_in_one_line():
    from torch_pepper.search import CMAESSearch

    s = CMAESSearch(torch.zeros(1, 2, 1), init_variance=0.1, rollouts=4, elites=2, seed=1)
    old = {k: v for k, v in s.state_dict().items() if k != "streams"}
    with pytest.raises(ValueError, match="older torch_pepper.*start a new run"):
        s.load_state_dict(old)
