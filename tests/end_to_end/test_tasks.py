"""The tasks' own runs end to end: the arm (Sec. 4.1), Bukin (Sec. 4.3) and NAO commands, their
files, determinism and learning thresholds."""

from __future__ import annotations

import json
import math
import statistics

import torch

from torch_pepper.cli import main
from torch_pepper.experiment import RunConfig, run_task
from torch_pepper.tasks import nao as nao_task
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)


def test_pepper_adaptive_repeats_exactly_and_learns_faster(tmp_path):
    cfg = RunConfig(algos=["pepper", "pepper-adaptive"], trials=4, iterations=30, rollouts=50, elites=25,
                    latent_dim=11, init_variance=15 * (math.pi / 180) ** 2)
    first = run_task(make_task(), cfg, tmp_path / "a", progress=False)["algorithms"]
    again = run_task(make_task(), cfg, tmp_path / "b", progress=False)["algorithms"]
    assert first["pepper-adaptive"]["return_mean"] == again["pepper-adaptive"]["return_mean"]
    assert first["pepper-adaptive"]["credit"] == "features" and "credit" not in first["pepper"]
    # feature credit (the arm is kinematic): ~43 of 50 at iteration 30; episode credit gets ~15
    assert first["pepper-adaptive"]["return_mean"][30] > 35.0
    assert first["pepper-adaptive"]["return_mean"][30] > first["pepper"]["return_mean"][30] + 15.0


def read(path):
    res = json.loads((path / "results.json").read_text())
    for e in res["algorithms"].values():
        e.pop("seconds")
    return res


def test_tiny_arm_command_writes_its_files(tmp_path):
    args = ["arm", "--trials", "2", "--iterations", "3", "--rollouts", "6", "--elites", "3", "--latent-dim", "2",
            "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    for name in ("results.json", "curves.png", "pairs.png", "arm.png", "table.md"):
        assert (tmp_path / "a" / name).stat().st_size > 0, name
    res = read(tmp_path / "a")
    assert res["task"] == "arm" and list(res["algorithms"]) == [
        "pepper", "pepper-isotropic", "power-static", "power-diagonal", "power-full", "power-joint", "cmaes"]
    for e in res["algorithms"].values():
        assert len(e["return_mean"]) == 4 and len(e["error_mean"]) == 4 and len(e["error_std"]) == 4
        assert len(e["final"]["return"]) == 2 and len(e["final"]["error"]) == 2
    # the torchrl CSV logger wrote the per-iteration metrics
    assert list((tmp_path / "a").rglob("*.csv"))
    # same seed, same results (seconds aside); another seed, other results
    assert main(args + ["--out", str(tmp_path / "b"), "--logger", "none"]) == 0
    assert read(tmp_path / "a") == read(tmp_path / "b")
    assert main(args + ["--out", str(tmp_path / "c"), "--seed", "1", "--logger", "none"]) == 0
    assert read(tmp_path / "c")["algorithms"]["pepper"] != read(tmp_path / "a")["algorithms"]["pepper"]


def test_seeded_pepper_run_learns_past_threshold(tmp_path):
    """5 trials x 40 iterations of the full 26-joint task. Measured: pepper 12.8 (every trial
    >= 9.0); the thesis's literal E-step order 9.7, power-static 9.2, the start 2.4."""
    cfg = RunConfig(algos=["pepper"], trials=5, iterations=40, rollouts=50, elites=25, latent_dim=11,
                    init_variance=15 * (torch.pi / 180) ** 2)
    e = run_task(make_task(), cfg, tmp_path, progress=False)["algorithms"]["pepper"]
    assert e["return_mean"][0] < 2.5
    assert e["return_mean"][40] > 11.0
    assert e["error_mean"][40] < 0.65 * e["error_mean"][0]  # measured 1.94 / 3.35


def test_bukin_command_writes_results_and_figure(tmp_path):
    assert main(["bukin", "--iterations", "5", "--out", str(tmp_path), "--no-progress"]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["task"] == "bukin" and res["config"]["iterations"] == 5
    e = res["algorithms"]["pepper"]
    assert len(e["return_mean"]) == 6 and len(e["distance_mean"]) == 6 and len(e["latent_dim"]) == 6
    assert set(e["final"]) >= {"return", "distance", "f", "angle_deg", "x", "y"}
    assert len(e["final"]["f"]) == 10
    assert (tmp_path / "fig410_pepper.png").stat().st_size > 10_000


def test_bukin_default_run_reaches_the_ridge_aligned(tmp_path):
    """The thesis's picture: the mean on the ridge, W's column along it (10 trials, seed 0)."""
    assert main(["bukin", "--out", str(tmp_path), "--no-progress"]) == 0
    final = json.loads((tmp_path / "results.json").read_text())["algorithms"]["pepper"]["final"]
    assert all(map(lambda v: v == v, final["f"]))  # no NaN
    assert statistics.median(final["f"]) <= 0.5
    assert sum(a <= 10.0 for a in final["angle_deg"]) >= 8


def test_bukin_auto_latent_dim_falls_to_one_on_the_ridge(tmp_path):
    assert main(["bukin", "--latent-dim", "auto", "--out", str(tmp_path), "--no-progress"]) == 0
    e = json.loads((tmp_path / "results.json").read_text())["algorithms"]["pepper"]
    dims = e["latent_dim"]
    assert dims[0] == 2.0 and len(dims) == 101
    assert statistics.mean(dims[50:]) <= 1.5  # mostly one direction once on the ridge
    assert statistics.median(e["final"]["f"]) <= 1.0
    assert (tmp_path / "latent_dim.png").stat().st_size > 5_000


def test_each_search_says_its_principal_direction(tmp_path):
    """PePPER: W's first column; CMA-ES: its covariance's top eigenvector; PoWER: none."""
    from torch_pepper.experiment import RunConfig, run_task
    from torch_pepper.tasks.bukin import Fig410Recorder, make_task

    recorder = Fig410Recorder(trial=0, elites=5)
    cfg = RunConfig(algos=["pepper", "cmaes", "power-diagonal"], trials=3, iterations=3, rollouts=20, elites=5,
                    latent_dim=1, init_variance=4.0, variance_floor=1e-28, temperature=0.01)
    algos = run_task(make_task(recorder), cfg, tmp_path, progress=False)["algorithms"]
    assert "angle_deg" in algos["pepper"]["final"] and "angle_deg" in algos["cmaes"]["final"]
    assert "angle_deg" not in algos["power-diagonal"]["final"]
    assert all(0.0 <= a <= 90.0 for a in algos["cmaes"]["final"]["angle_deg"])
    unit = recorder.frames["cmaes"][3]["direction"]
    assert abs(unit[0] ** 2 + unit[1] ** 2 - 1.0) < 1e-9  # an eigenvector
    assert recorder.frames["power-diagonal"][3]["direction"] is None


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
