"""Asking and telling: failed rollouts, timeouts, bad input (one clear error, nothing lost),
settings that differ, an unreachable storage, the command line's exit codes, export and plot."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("optuna")
from optuna.storages import InMemoryStorage
from optuna.trial import TrialState

from torch_pepper.study import PolicyStudy, RolloutError, StorageUnreachable, StudySpec
from torch_pepper.study.records import FAIL_REASON
from torch_pepper.study.report import export, history, plot, status

ROOT = Path(__file__).resolve().parents[2]
SPEC = StudySpec(action_dim=2, steps=3, bases=2, rollouts=4, seed=1, low=-0.5, high=0.5, init_variance=0.5)


def _rewards(r) -> list[float]:
    return [-abs(a[0] - 0.2) - abs(a[1] + 0.1) for a in r.actions]


@pytest.fixture
def study():
    return PolicyStudy.create("s", SPEC, InMemoryStorage())


def test_ask_gives_theta_and_clipped_trajectory(study):
    import torch

    r = study.ask()
    assert (r.iteration, r.slot) == (0, 0)
    theta = torch.tensor(r.theta)  # (d, p)
    assert theta.shape == (2, 2) and len(r.actions) == 3 and len(r.actions[0]) == 2
    phi = SPEC.phi()  # (T, p)
    want = (phi @ theta.T).clamp(-0.5, 0.5)  # s0 = 0.5: some actions lie beyond the bounds
    assert torch.equal(torch.tensor(r.actions), want) and (want.abs() == 0.5).any()
    assert study.ask().slot == 1  # not the pending one


def test_failed_rollout_is_handed_out_again_with_its_theta(study):
    r = study.ask()
    study.fail(r.id, "fell over")
    again = study.ask()
    assert again.slot == r.slot and again.theta == r.theta and again.id != r.id
    t = study.storage.get_trial(study.storage.get_trial_id_from_study_id_trial_number(study.study_id, r.id))
    assert t.state == TrialState.FAIL and t.user_attrs[FAIL_REASON] == "fell over"


def test_failed_rollout_with_reward_counts_with_that_return(study):
    r = study.ask()
    out = study.fail(r.id, "fell", reward=-5.0)
    assert out["return"] == -5.0 and study.progress()["told"] == {str(r.slot): [out_id(study, r.id), -5.0,
                                                                                           [0.0, 0.0, -5.0]]}
    assert study.ask().slot != r.slot


def out_id(study, number: int) -> int:
    return study.storage.get_trial_id_from_study_id_trial_number(study.study_id, number)


def test_timeout_hands_out_again_and_a_late_tell_counts_until_then(study):
    first = [study.ask(timeout=0.2) for _ in range(4)]
    with pytest.raises(TimeoutError, match="pending"):
        study.ask(wait=0.05)
    time.sleep(0.3)
    study.tell(first[0].id, _rewards(first[0]))  # late, but its slot was not handed out again: counted
    again = study.ask()
    assert again.slot == first[1].slot and again.theta == first[1].theta
    with pytest.raises(RolloutError, match="timeout"):
        study.tell(first[1].id, _rewards(first[1]))  # handed out again meanwhile


def test_tell_and_ask_next_in_one_call(study):
    r = study.ask()
    out = study.tell(r.id, _rewards(r), ask_next=True)
    assert out["next"]["slot"] == 1 and out["next"]["iteration"] == 0
    rest = [study.ask(), study.ask()]
    out = study.tell(out["next"]["id"], _rewards(r), ask_next=True)
    assert out["next"] is None  # the other two are pending
    for x in rest:
        out = study.tell(x.id, _rewards(x), ask_next=True)
    assert out["updated"] and out["next"]["iteration"] == 1 and out["next"]["slot"] == 0


def test_update_once_all_told_and_the_next_iteration(study):
    rs = [study.ask() for _ in range(4)]
    outs = [study.tell(r.id, _rewards(r)) for r in rs]
    assert [o["updated"] for o in outs] == [False, False, False, True]
    assert study.updates == [0] and study.ask().iteration == 1
    h = history(study)
    assert len(h["means"]) == 2 and h["means"][1] != h["means"][0]
    assert h["returns"] == [[o["return"] for o in outs]]


@pytest.mark.parametrize("rewards, match", [
    ([1.0, 2.0], "has 2 values but .* T=3"),
    ([1.0, float("nan"), 0.0], "not a finite number"),
    ([1.0, float("inf"), 0.0], "not a finite number"),
    ("abc", "list of 3 numbers"),
])
def test_bad_rewards_are_refused_and_lose_nothing(study, rewards, match):
    r0, r1 = study.ask(), study.ask()
    study.tell(r0.id, _rewards(r0))
    before = study.progress()
    with pytest.raises(ValueError, match=match):
        study.tell(r1.id, rewards)
    assert study.progress() == before
    study.tell(r1.id, _rewards(r1))  # still pending: it can be told right
    assert len(study.progress()["told"]) == 2


def test_unknown_and_twice_told_ids(study):
    r = study.ask()
    with pytest.raises(RolloutError, match="no rollout 99"):
        study.tell(99, [0.0] * 3)
    study.tell(r.id, _rewards(r))
    with pytest.raises(RolloutError, match="closed before \\(told\\)"):
        study.tell(r.id, _rewards(r))
    assert len(study.progress()["told"]) == 1


def test_other_settings_and_other_dims_are_refused(study):
    storage = study.storage
    with pytest.raises(ValueError, match="rollouts: 4 vs 5"):
        PolicyStudy.create("s", StudySpec(**{**SPEC.to_dict(), "rollouts": 5}), storage)
    assert PolicyStudy.create("s", SPEC, storage).spec == SPEC  # the same settings: opened
    with pytest.raises(ValueError, match="action dim d=2, not 3"):
        PolicyStudy.open("s", storage, action_dim=3)
    with pytest.raises(ValueError, match="steps T=3, not 4"):
        PolicyStudy.open("s", storage, steps=4)
    with pytest.raises(ValueError, match="no study 'other'"):
        PolicyStudy.open("other", storage)


def test_bad_settings_say_what_to_give():
    with pytest.raises(ValueError, match="unknown algorithm"):
        StudySpec(action_dim=2, steps=3, algo="nope")
    with pytest.raises(ValueError, match="elites k=9 must be at most rollouts H=4"):
        StudySpec(action_dim=2, steps=3, rollouts=4, elites=9)
    with pytest.raises(ValueError, match="features must be 3 x"):
        StudySpec(action_dim=2, steps=3, features=[[1.0]])


def test_unreachable_storage_says_so(tmp_path):
    with pytest.raises(StorageUnreachable, match="does not exist"):
        PolicyStudy.create("s", SPEC, f"sqlite:///{tmp_path}/no/such/folder/s.db")
    start = time.monotonic()
    with pytest.raises(StorageUnreachable, match="cannot be reached"):
        PolicyStudy.open("s", "grpc://127.0.0.1:9", retry=1.0)
    assert time.monotonic() - start < 30


def _cli(*args, stdin=None):
    return subprocess.run([sys.executable, "-m", "torch_pepper", "study", *args], cwd=ROOT, input=stdin,
                          capture_output=True, text=True, timeout=120, check=False)


def test_command_line_errors_are_one_line_with_exit_2(tmp_path):
    url = f"sqlite:///{tmp_path}/c.db"
    assert _cli("create", "c", "--storage", url, "--action-dim", "2", "--steps", "3", "--rollouts", "2").returncode == 0
    r = json.loads(_cli("ask", "c", "--storage", url).stdout)
    for stdin, match in ((json.dumps({"id": r["id"], "rewards": [1, 2]}), "has 2 values"),
                         (json.dumps({"id": r["id"], "rewards": [1, 2, float("nan")]}), "not a finite number"),
                         ("not json", "not JSON"), (json.dumps({"id": 7, "return": 1.0}), "no rollout 7")):
        proc = _cli("tell", "c", "--storage", url, stdin=stdin)
        assert proc.returncode == 2 and match in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = _cli("create", "c", "--storage", url, "--action-dim", "2", "--steps", "4")
    assert proc.returncode == 2 and "steps: 3 vs 4" in proc.stderr
    assert _cli("tell", "c", "--storage", url, stdin=json.dumps({"id": r["id"], "return": 1.5})).returncode == 0
    st = json.loads(_cli("status", "c", "--storage", url, "--json").stdout)
    assert (st["iteration"], st["told"], st["return_mean"]) == (0, 1, [1.5])


def test_export_is_read_by_load_policy_and_plot_draws(study, tmp_path):
    import torch
    from tensordict import TensorDict

    from torch_pepper.playback.saved_policy import load_policy

    for _ in range(8):
        r = study.ask()
        study.tell(r.id, _rewards(r))
    results = export(study, tmp_path)
    entry = results["algorithms"]["pepper-adaptive"]
    assert len(entry["return_mean"]) == 2 and entry["final"]["return"] == [entry["return_mean"][-1]]
    assert json.loads((tmp_path / "results.json").read_text())["algorithms"]["pepper-adaptive"]["means"] == \
        history(study)["means"]
    actor = load_policy(tmp_path)
    mean = torch.tensor(history(study)["means"][-1], dtype=torch.float64)
    td = actor(TensorDict({}, batch_size=()))
    want = (SPEC.phi().double()[0] @ mean.T).clamp(-0.5, 0.5)
    assert torch.allclose(td["action"].double(), want, atol=1e-6)
    assert status(study)["iteration"] == 2
    from torch_pepper.plotting import plot_curves  # the other commands' figure reads the export

    plot_curves(results, tmp_path / "curves.png", ylabel="return")
    assert (tmp_path / "curves.png").stat().st_size > 5000
    png = plot(study, tmp_path / "curve.png")
    assert png.stat().st_size > 5000
