"""Faults during a run: a kill at a named moment (a forked child that dies like ``kill -9``,
without clean-up, as it publishes a named file), then ``resume``; bad configurations; a
failing run beside a finished one. A finished run's outputs are complete after any kill and
resume, and nothing damages earlier results."""

import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
from pathlib import Path

import pytest
import torch

from torch_pepper.experiment import storage
from torch_pepper.experiment import IterationHook, RunConfig, Task, run_task
from torch_pepper.search import CMAESSearch, make_search
from torch_pepper.experiment.storage import LOCK_NAME, TEMP_MARK, FolderInUseError, locked_folder
from torch_pepper.tasks import TASKS
from torch_pepper.tasks import arm as arm_task
from torch_pepper.tasks import bukin as bukin_task

torch.set_num_threads(1)

KILLED = 137


def killed_while_publishing(name: str, n: int, fn) -> None:
    """Run ``fn()`` in a forked child that exits at once (``os._exit``: no ``except``, no
    ``finally``, like ``kill -9``) when it is about to publish ``name`` for the ``n``-th time,
    the file written to its temporary name."""

    def child() -> None:
        calls, publish = [0], storage._publish

        def dying_publish(tmp, path):
            if Path(path).name == name:
                calls[0] += 1
                if calls[0] == n:
                    os._exit(KILLED)
            publish(tmp, path)

        storage._publish = dying_publish
        try:
            fn()
        finally:
            os._exit(0 if calls[0] < n else 1)

    proc = multiprocessing.get_context("fork").Process(target=child)
    proc.start()
    proc.join()
    assert proc.exitcode == KILLED, f"the run ended before its {n}-th {name}: make it longer"


def _hold(folder: Path, held, release) -> None:
    with locked_folder(folder):
        held.set()
        release.wait()


@contextlib.contextmanager
def another_run_holds(folder: Path):
    """A live process holds ``folder``'s lock while the block runs; yields its pid."""
    ctx = multiprocessing.get_context("fork")
    held, release = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_hold, args=(folder, held, release))
    proc.start()
    try:
        assert held.wait(30), "the other process did not take the lock"
        yield proc.pid
    finally:
        release.set()
        proc.join()


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if TEMP_MARK in p.name)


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


def small_config(**kw) -> RunConfig:
    return RunConfig(**dict(dict(algos=["pepper", "power-full"], trials=2, iterations=4, rollouts=6, elites=3,
                                 latent_dim=2, init_variance=0.01, checkpoint_every=0.0), **kw))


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


def test_resume_of_a_finished_run_rebuilds_a_corrupt_results_json(tmp_path):
    results = run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)
    (tmp_path / "results.json").write_text('{"task": "arm", "algo')
    again = run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False, resume=True)
    assert again == results == json.loads((tmp_path / "results.json").read_text())  # seconds too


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


@pytest.mark.parametrize("setting, value", [
    ("trials", 0), ("trials", -1), ("iterations", -1), ("algos", []), ("algos", ["pepper", "pepper"]),
    ("algos", ["nope"]), ("rollouts", 0), ("elites", 0), ("elites", 7), ("latent_dim", 0),
    ("variance_floor", -1.0), ("variance_floor", 0.0), ("variance_floor", math.nan),
    ("checkpoint_every", -1.0), ("checkpoint_every", math.nan), ("init_variance", 0.0),
    ("init_variance", -1.0), ("init_variance", math.nan), ("init_variance", math.inf), ("device", "foo"),
])
def test_nonsensical_configurations_are_refused_by_name(setting, value):
    with pytest.raises(ValueError, match=f"RunConfig.{setting}"):
        small_config(**{setting: value})


@pytest.mark.parametrize("s0", [0.0, -1.0, math.nan, math.inf])
def test_cmaes_refuses_a_non_positive_initial_variance(s0):
    with pytest.raises(ValueError, match="initial variance"):
        CMAESSearch(torch.zeros(2, 3, 1), init_variance=s0, rollouts=6, elites=3, seed=0)
    with pytest.raises(ValueError, match="init_variance"):
        make_search("cmaes", action_dim=3, feature_dim=1, batch_shape=(2,), rollouts=6, elites=3, init_variance=s0)


def test_a_hook_without_state_is_refused():
    with pytest.raises(TypeError, match="state_dict"):
        Task(name="t", env=None, action_dim=1, feature_dim=1, on_iteration=lambda *a: None)


def test_a_setting_changed_after_the_config_was_made_is_checked_when_the_run_starts(tmp_path):
    cfg = small_config()
    cfg.trials = 0
    with pytest.raises(ValueError, match="RunConfig.trials"):
        run_task(arm_task.make_task(num_joints=5), cfg, tmp_path / "a", progress=False)
    assert not (tmp_path / "a").exists()


def test_a_second_run_into_a_folder_in_use_is_refused_and_leaves_it_alone(tmp_path):
    run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)
    with another_run_holds(tmp_path) as pid:
        before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
        for resume in (False, True):
            with pytest.raises(FolderInUseError, match=f"in use by the run of process {pid}") as caught:
                run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False, resume=resume)
            assert isinstance(caught.value, RuntimeError) and "\n" not in str(caught.value)
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert not (tmp_path / LOCK_NAME).exists()  # the other process removed its lock at its end


def test_the_lock_of_a_killed_run_is_taken_over_with_a_warning(tmp_path):
    def run():
        run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)

    killed_while_publishing("checkpoint.pt", 2, run)
    dead = int((tmp_path / LOCK_NAME).read_text())
    with pytest.warns(RuntimeWarning, match=f"left by process {dead}, which is no longer running") as caught:
        run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False, resume=True)
    assert len([w for w in caught if "no longer running" in str(w.message)]) == 1
    assert not (tmp_path / LOCK_NAME).exists()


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
