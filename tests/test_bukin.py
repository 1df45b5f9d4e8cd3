"""Sec. 4.3 end to end: the Bukin command, its files, and the thesis's qualitative result."""

import json
import statistics

import torch

from torch_pepper.cli import main
from torch_pepper.envs.bukin import BukinEnv, bukin6
from torch_pepper.tasks.bukin import ridge_angle_deg

torch.set_num_threads(1)


def test_bukin_function_and_env():
    assert bukin6(torch.tensor([-10.0, 1.0], dtype=torch.float64)).item() < 1e-6
    # on the ridge y = 0.01 x^2 only the |x + 10| term is left
    assert abs(bukin6(torch.tensor([-12.0, 1.44], dtype=torch.float64)).item() - 0.02) < 1e-6
    assert abs(bukin6(torch.tensor([-10.0, 1.04])).item() - 20.0) < 1e-3
    td = BukinEnv().episode(torch.tensor([[[-10.0], [1.04]], [[-12.0], [1.44]]], dtype=torch.float64))
    assert torch.allclose(td["next", "reward"].flatten(), -torch.tensor([20.0, 0.02], dtype=torch.float64), atol=1e-6)
    assert ridge_angle_deg(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0])).item() == 90.0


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
                    latent_dim=1, init_variance=4.0, variance_floor=1e-12)
    algos = run_task(make_task(recorder), cfg, tmp_path, progress=False)["algorithms"]
    assert "angle_deg" in algos["pepper"]["final"] and "angle_deg" in algos["cmaes"]["final"]
    assert "angle_deg" not in algos["power-diagonal"]["final"]
    assert all(0.0 <= a <= 90.0 for a in algos["cmaes"]["final"]["angle_deg"])
    unit = recorder.frames["cmaes"][3]["direction"]
    assert abs(unit[0] ** 2 + unit[1] ** 2 - 1.0) < 1e-9  # an eigenvector
    assert recorder.frames["power-diagonal"][3]["direction"] is None
