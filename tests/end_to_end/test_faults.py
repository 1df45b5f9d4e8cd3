"""Faults during a run: a kill at a named moment (a forked child that dies like ``kill -9``,
without clean-up, as it publishes a named file), then ``resume``; a failing algorithm, a
simulator that turns NaN, a dying NAO worker. A finished run's outputs are complete after any
kill and resume, and nothing damages earlier results."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
from pathlib import Path

import pytest
import torch

from tests.helpers import (
    DEFAULTS,
    Interrupt,
    config,
    killed_while_publishing,
    small_config,
    temporaries,
)
from torch_pepper.rollouts.nao import NaoRolloutPool
from torch_pepper.pools.players import PlayerPool
from torch_pepper.experiment import IterationHook, RunConfig, run_task, storage
from torch_pepper.tasks import TASKS
from torch_pepper.tasks import arm as arm_task
from torch_pepper.tasks import bukin as bukin_task
from torch_pepper.tasks import nao as nao_task
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)


def without_seconds(results: dict) -> dict:
    results = json.loads(json.dumps(results))
    for entry in results["algorithms"].values():
        entry.pop("seconds")
    return results


def arm_config() -> RunConfig:
    return RunConfig(algos=["pepper", "power-diagonal"], trials=2, iterations=3, rollouts=6, elites=3,
                     latent_dim=2, init_variance=0.01, checkpoint_every=0.0)


ARM_FILES = ("results.json", "curves.png", "pairs.png", "table.md", "arm.png")


@pytest.fixture(scope="module")
def arm_full(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm_full")
    return out, arm_task.run(arm_config(), out, progress=False)


@pytest.mark.parametrize("name, n", [
    ("curves.png", 1),  # after pepper, before power-diagonal
    ("checkpoint.pt", 7),  # within power-diagonal (pepper: 0..3 and its end)
    ("results.json", 2),  # after the last algorithm
    ("pairs.png", 1),  # the final figures
    ("table.md", 2),
    ("arm.png", 1),
])
def test_arm_run_killed_anywhere_resumes_to_complete_outputs(tmp_path, arm_full, monkeypatch, name, n):
    full_out, full = arm_full
    killed_while_publishing(name, n, lambda: arm_task.run(arm_config(), tmp_path, progress=False))
    assert temporaries(tmp_path), "the kill left the file being written"
    titles = []
    plot_arm = arm_task.plot_arm
    monkeypatch.setattr(arm_task, "plot_arm", lambda env, theta, path, title: (titles.append(title),
                                                                               plot_arm(env, theta, path, title)))
    resumed = arm_task.run(arm_config(), tmp_path, progress=False, resume=True)
    assert without_seconds(resumed) == without_seconds(full)
    assert without_seconds(json.loads((tmp_path / "results.json").read_text())) == without_seconds(full)
    assert temporaries(tmp_path) == []
    for f in ARM_FILES:
        assert (tmp_path / f).stat().st_size > 0, f
    assert (tmp_path / "table.md").read_text() == (full_out / "table.md").read_text()
    assert titles == ["pepper, best of 2 trials after 3 iterations"]  # the lead, from the restored hook


def test_bukin_run_killed_while_drawing_resumes_with_its_figure(tmp_path):
    d = TASKS["bukin"].defaults
    cfg = RunConfig(algos=["pepper"], trials=2, iterations=3, rollouts=d["rollouts"], elites=d["elites"],
                    latent_dim=1, init_variance=d["init_variance"], variance_floor=d["variance_floor"],
                    checkpoint_every=0.0, extra={"temperature": d["temperature"]})
    full = bukin_task.run(cfg, tmp_path / "full", progress=False)
    killed_while_publishing("fig410_pepper.png", 1, lambda: bukin_task.run(cfg, tmp_path / "cut", progress=False))
    assert not (tmp_path / "cut" / "fig410_pepper.png").exists()
    resumed = bukin_task.run(cfg, tmp_path / "cut", progress=False, resume=True)
    assert without_seconds(resumed) == without_seconds(full)
    assert (tmp_path / "cut" / "fig410_pepper.png").stat().st_size > 10_000
    assert temporaries(tmp_path / "cut") == []


class Keeper(IterationHook):
    """Keeps each algorithm's last iteration, as NAO's pose recorder keeps its means."""

    def __init__(self):
        self.last = {}

    def __call__(self, algo, iteration, search, td):
        self.last[algo] = iteration

    def state_dict(self):
        return {"last": dict(self.last)}

    def load_state_dict(self, state):
        self.last = dict(state["last"])


def test_resume_of_a_run_killed_after_its_last_checkpoint_restores_the_hook(tmp_path):
    def run():
        run_task(arm_task.make_task(num_joints=5, on_iteration=Keeper()), small_config(), tmp_path, progress=False)

    killed_while_publishing("results.json", 3, run)  # the last write, after the last checkpoint
    state = storage.load_checkpoint(tmp_path)
    assert state["current"] is None and list(state["results"]["algorithms"]) == ["pepper", "power-full"]
    hook = Keeper()
    results = run_task(arm_task.make_task(num_joints=5, on_iteration=hook), small_config(), tmp_path,
                       progress=False, resume=True)
    assert hook.last == {"pepper": 4, "power-full": 4}  # what a task draws its figures from
    assert json.loads((tmp_path / "results.json").read_text()) == results


def test_hook_state_is_checkpointed_between_algorithms(tmp_path):
    def run():
        run_task(arm_task.make_task(num_joints=5, on_iteration=Keeper()), small_config(), tmp_path, progress=False)

    killed_while_publishing("checkpoint.pt", 7, run)  # 0..4 and the end of pepper, then power-full's first
    hook = Keeper()
    run_task(arm_task.make_task(num_joints=5, on_iteration=hook), small_config(), tmp_path, progress=False,
             resume=True)
    assert hook.last == {"pepper": 4, "power-full": 4}


def test_a_new_run_that_fails_at_once_keeps_the_finished_results(tmp_path):
    run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(ValueError, match="latent"):  # 6 latent dims of a 5-joint arm
        run_task(arm_task.make_task(num_joints=5), small_config(latent_dim=6), tmp_path, progress=False)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    # a failing run in a folder of its own still records how far it got and why
    with pytest.raises(ValueError, match="latent"):
        run_task(arm_task.make_task(num_joints=5), small_config(latent_dim=6), tmp_path / "new", progress=False)
    assert "latent" in json.loads((tmp_path / "new" / "results.json").read_text())["error"]


class NaNRewards:
    """The task's env, whose rewards turn NaN after ``after`` calls (a simulator gone wrong)."""

    def __init__(self, env, after: int):
        self.env, self.after, self.calls = env, after, 0

    def episode(self, theta):
        td = self.env.episode(theta)
        self.calls += 1
        if self.calls > self.after:
            td.set(("next", "reward"), torch.full_like(td.get(("next", "reward")), math.nan))
        return td


def strict_json(path: Path):
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_a_run_failing_on_nan_rewards_writes_strict_json_with_null(tmp_path):
    task = arm_task.make_task(num_joints=5)
    task = dataclasses.replace(task, env=NaNRewards(task.env, after=2))  # the evaluation and rollouts of 0, 1
    with pytest.raises(ValueError, match="NaN"):  # the update refuses the NaN rewards
        run_task(task, small_config(algos=["pepper"]), tmp_path, progress=False)
    record = strict_json(tmp_path / "results.json")
    entry = record["algorithms"]["pepper"]
    assert "error" in record and entry["partial"] is True
    assert entry["return_mean"][0] > 0 and entry["return_mean"][1] is None and entry["final"]["return"] == [None, None]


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


def test_dead_worker_is_retried_then_reported(tmp_path, monkeypatch, capfd):
    """A worker death is recovered once (fresh workers, the episodes re-run) with a warning on
    stderr; deaths at every try stop the run with the results so far saved and a RuntimeError
    naming the worker and what it was doing."""
    cfg = RunConfig(algos=["pepper"], trials=1, iterations=2, rollouts=4, elites=2,
                    latent_dim=DEFAULTS["latent_dim"], init_variance=DEFAULTS["init_variance"],
                    variance_floor=DEFAULTS["variance_floor"])
    original, original_send = NaoRolloutPool.episode, PlayerPool._send
    calls, killed = [], []

    def kill(pool, i):
        killed.append(pool.worker_pids[i])
        os.kill(killed[-1], signal.SIGKILL)
        pool.worker_processes[i].join(5)

    def send(self, i, msg, doing):
        original_send(self, i, msg, doing)
        if len(calls) == 2 and msg[0] == "play" and i == 1:
            kill(self, 1)  # just sent its first episode: it dies while simulating it

    def dying(self, theta):
        calls.append(1)
        # call 1: the mean before any update (works); 2: iteration 1's rollouts (worker 1 dies
        # mid-episode, the retry 3 works: recovered); 4 and its retry 5: the mean after
        # iteration 1 (worker 1 found dead both times)
        if len(calls) in (4, 5):
            self.start()
            kill(self, 1)
        return original(self, theta)

    monkeypatch.setattr(NaoRolloutPool, "episode", dying)
    monkeypatch.setattr(PlayerPool, "_send", send)
    with pytest.raises(RuntimeError, match=r"NaoRolloutPool worker 1 \(pid \d+, exit code -9\) died while idle "
                                           r"between calls \(found dead before a call of 1 episode\)") as err:
        nao_task.run(cfg, tmp_path, progress=False, workers=2)
    assert len(calls) == 5 and f"pid {killed[-1]}," in str(err.value)
    warnings = [line for line in capfd.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 2, warnings  # calls 2 and 4 were retried, call 5 was the last try
    assert (f"NaoRolloutPool worker 1 (pid {killed[0]}, exit code -9) died while simulating episode 1 of 4"
            in warnings[0]) and "fresh workers (1 retry left)" in warnings[0]
    assert f"worker 1 (pid {killed[1]}, exit code -9) died while idle" in warnings[1]
    res = json.loads((tmp_path / "results.json").read_text())
    assert f"worker 1 (pid {killed[-1]}" in res["error"] and res["algorithms"]["pepper"]["partial"] is True
    assert len(res["algorithms"]["pepper"]["return_mean"]) == 1  # iteration 0 was recorded
