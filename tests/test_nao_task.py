"""``torch-pepper nao`` end to end: results.json, the three figures, learning, the success rule,
worker death."""

from __future__ import annotations

import json
import os
import signal

import pytest
import torch

from torch_pepper.cli import main
from torch_pepper.envs.nao import LIFT_HEIGHT, SUCCESS_SECONDS, NaoRolloutPool, succeeded
from torch_pepper.experiment import RunConfig
from torch_pepper.search import episode_returns, make_search
from torch_pepper.tasks import TASKS
from torch_pepper.tasks import nao as nao_task

torch.set_num_threads(1)
DEFAULTS = TASKS["nao"].defaults


def test_tiny_nao_command_writes_results_and_figures(tmp_path):
    argv = ["nao", "--iterations", "2", "--rollouts", "6", "--elites", "2", "--workers", "1",
            "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["task"] == "nao" and res["config"]["iterations"] == 2 and res["config"]["rollouts"] == 6
    e = res["algorithms"]["pepper"]
    for key in ("return_mean", "return_std", "left_foot_height_mean", "head_height_mean", "fallen_mean",
                "held_seconds_mean", "success_mean", "latent_dim"):
        assert len(e[key]) == 3, key  # index 0 = before any update
    assert e["successes"] == {str(i): round(share) for i, share in enumerate(e["success_mean"])}
    assert e["successes"]["2"] == sum(nao_task.successes(e["final"])) and e["successes"]["0"] == 0
    assert set(e["final"]) >= {"return", "left_foot_height", "held_seconds", "fallen", "head_height"}
    assert len(e["final"]["return"]) == 1 and e["seconds"] > 0
    assert e["fallen_mean"][0] == 0.0 and 0.45 < e["head_height_mean"][0] < 0.6  # M = 0 stands
    assert abs(e["left_foot_height_mean"][0]) < 3e-3
    for name in ("successes.png", "final_pose.png", "first_iterations.png", "grid.png"):
        assert (tmp_path / name).stat().st_size > 5_000, name


def test_env_adapter_any_leading_shape_and_successes():
    env = nao_task.NaoEpisodes(workers=1)
    theta = torch.zeros(2, 1, 1, 26, 2)
    td = env.episode(theta)
    assert td.batch_size == torch.Size([2, 1, 1, 5]) and td.names[-1] == "time"
    m = nao_task.metrics(td, None)
    assert set(m) == {"left_foot_height", "head_height", "fallen", "held_seconds", "success"}
    assert all(v.shape == (2, 1) for v in m.values())
    assert m["success"].eq(0).all()  # standing still lifts nothing
    assert nao_task.successes({"left_foot_height": [0.04, 0.04, 0.02], "held_seconds": [1.5, 0.5, 2.0],
                               "fallen": [0.0, 0.0, 0.0]}) == [True, False, False]
    env.close()


def test_one_success_rule_on_floats_arrays_and_tensors():
    """3 cm and 1 s are inclusive, a fall always fails; the rule answers alike for floats,
    tensors and results.json's lists (tasks.nao.successes and success_counts use it)."""
    foot = [LIFT_HEIGHT, LIFT_HEIGHT - 1e-6, 0.09, 0.09, 0.05]
    held = [SUCCESS_SECONDS, 2.0, SUCCESS_SECONDS - 1e-6, 2.0, 2.0]
    fallen = [0.0, 0.0, 0.0, 1.0, 0.0]
    expected = [True, False, False, False, True]
    assert [bool(succeeded(h, s, f)) for h, s, f in zip(foot, held, fallen)] == expected
    assert [bool(succeeded(h, s, bool(f))) for h, s, f in zip(foot, held, fallen)] == expected
    t = succeeded(torch.tensor(foot), torch.tensor(held), torch.tensor(fallen))
    assert t.dtype == torch.bool and t.tolist() == expected
    assert nao_task.successes({"left_foot_height": foot, "held_seconds": held, "fallen": fallen}) == expected


def test_success_counts_and_their_figure(tmp_path):
    """Counts per iteration from the per-iteration share; the figure pools the trials of several
    runs, its band the Wilson interval (inside [0, 1], not empty at 0 or n of n)."""
    from torch_pepper.plotting.nao import plot_successes, wilson_interval

    entry = {"success_mean": [0.0, 0.1, 0.3, 0.8]}
    assert nao_task.success_counts(entry, 10) == {"0": 0, "1": 1, "2": 3, "3": 8}
    low, high = wilson_interval([0, 5, 10], 10)
    assert low[0] == 0.0 and 0.2 < high[0] < 0.35 and high[2] == 1.0 and 0.65 < low[2] < 0.8
    assert abs(low[1] + high[1] - 1.0) < 1e-12  # symmetric about 1/2
    runs = [{"config": {"seed": s, "trials": 10, "rollouts": 20},
             "algorithms": {"pepper": {"successes": nao_task.success_counts(entry, 10)}}} for s in (0, 1)]
    assert plot_successes(runs, tmp_path / "s.png").stat().st_size > 5_000
    with pytest.raises(ValueError, match="at least one run"):
        plot_successes([], tmp_path / "t.png")
    with pytest.raises(ValueError, match="none of these runs has per-iteration success counts"):
        plot_successes(runs, tmp_path / "u.png", algos=["pibb"])
    assert not (tmp_path / "t.png").exists() and not (tmp_path / "u.png").exists()


def test_short_learning_run_improves_the_return():
    """3 iterations of 10 rollouts (3 best) from M = 0, in-process: the mean policy's return
    grows from ~1 (standing still, exp(0)) -- measured 0.98 -> 26.2 (seed 0; seeds 1, 2:
    0.98 -> 2.0, 0.98 -> 37 after 3 iterations), so a 3x threshold has a wide margin."""
    task = nao_task.make_task(workers=1)
    search = make_search("pepper", action_dim=26, feature_dim=2, batch_shape=(1,), rollouts=10, elites=3,
                         init_variance=DEFAULTS["init_variance"], latent_dim=DEFAULTS["latent_dim"],
                         variance_floor=DEFAULTS["variance_floor"], seed=0)
    try:
        start = episode_returns(task.env.episode(search.mean.unsqueeze(-3)))[0, 0].item()
        for _ in range(3):
            search.tell(task.env.episode(search.ask()))
        end = episode_returns(task.env.episode(search.mean.unsqueeze(-3)))[0, 0].item()
    finally:
        task.env.close()
    assert 0.5 < start < 1.5
    assert end > 3.0 * start, (start, end)


def test_dead_worker_is_retried_then_reported(tmp_path, monkeypatch, capfd):
    """A worker death is recovered once (fresh workers, the episodes re-run) with a warning on
    stderr; deaths at every try stop the run with the results so far saved and a RuntimeError
    naming the worker and what it was doing."""
    cfg = RunConfig(algos=["pepper"], trials=1, iterations=2, rollouts=4, elites=2,
                    latent_dim=DEFAULTS["latent_dim"], init_variance=DEFAULTS["init_variance"],
                    variance_floor=DEFAULTS["variance_floor"])
    original, original_send = NaoRolloutPool.episode, NaoRolloutPool._send
    calls, killed = [], []

    def kill(pool, i):
        killed.append(pool.worker_pids[i])
        os.kill(killed[-1], signal.SIGKILL)
        pool.worker_processes[i].join(5)

    def send(self, i, msg, doing):
        original_send(self, i, msg, doing)
        if len(calls) == 2 and msg[0] == "episodes" and i == 1:
            kill(self, 1)  # just sent its two episodes: it dies while simulating them

    def dying(self, theta):
        calls.append(1)
        # call 1: the mean before any update (works); 2: iteration 1's rollouts (worker 1 dies
        # mid-episode, the retry 3 works: recovered); 4 and its retry 5: the mean after
        # iteration 1 (worker 1 found dead both times)
        if len(calls) in (4, 5):
            self.start(theta[..., 0, 0].numel())
            kill(self, 1)
        return original(self, theta)

    monkeypatch.setattr(NaoRolloutPool, "episode", dying)
    monkeypatch.setattr(NaoRolloutPool, "_send", send)
    with pytest.raises(RuntimeError, match=r"NaoRolloutPool worker 1 \(pid \d+, exit code -9\) died while idle "
                                           r"between calls \(found dead before standing by") as err:
        nao_task.run(cfg, tmp_path, progress=False, workers=2)
    assert len(calls) == 5 and f"pid {killed[-1]}," in str(err.value)
    warnings = [line for line in capfd.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 2, warnings  # calls 2 and 4 were retried, call 5 was the last try
    assert (f"NaoRolloutPool worker 1 (pid {killed[0]}, exit code -9) died while simulating episodes 2-3 of 4"
            in warnings[0]) and "fresh workers (1 retry left)" in warnings[0]
    assert f"worker 1 (pid {killed[1]}, exit code -9) died while idle" in warnings[1]
    res = json.loads((tmp_path / "results.json").read_text())
    assert f"worker 1 (pid {killed[-1]}" in res["error"] and res["algorithms"]["pepper"]["partial"] is True
    assert len(res["algorithms"]["pepper"]["return_mean"]) == 1  # iteration 0 was recorded
