"""Sec. 4.1 end to end: the arm command, its files, determinism, a learning threshold, and
the CMA-ES adapter over pycma."""

import json

import torch

from torch_pepper.cli import main
from torch_pepper.experiment import RunConfig, run_task
from torch_pepper.search import CMAESSearch
from torch_pepper.tasks.arm import make_task

torch.set_num_threads(1)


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


def test_cmaes_adapter_calls_pycma_and_improves():
    import cma

    env = make_task(num_joints=5).env
    search = CMAESSearch(torch.zeros(2, 5, 19), init_variance=0.01, rollouts=12, elites=6, seed=3)
    assert all(isinstance(es, cma.CMAEvolutionStrategy) for es in search.es)
    first = env.episode(search.mean.unsqueeze(-3))["next", "reward"].sum((-3, -2, -1))
    for _ in range(30):
        search.tell(env.episode(search.ask()))
    assert all(es.countiter == 30 for es in search.es)
    last = env.episode(search.mean.unsqueeze(-3))["next", "reward"].sum((-3, -2, -1))
    assert (last > first + 2.0).all()
    # every stopping tolerance is off: it would run on
    assert not any(es.stop() for es in search.es)
