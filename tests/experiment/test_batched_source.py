"""The door for a batched simulator: every algorithm of the registry learns through an episode
source that is not the arm -- ``examples/batched_simulator.py``'s point mass, a plain
``episode(theta)`` on tensors -- run by the same runner as the thesis's tasks."""

import importlib.util
from pathlib import Path

import pytest
import torch

from torch_pepper.experiment import EpisodeSource, RunConfig, run_task
from torch_pepper.names import ALGORITHMS, installed

torch.set_num_threads(1)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "batched_simulator.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("batched_simulator", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_point_mass_is_an_episode_source_of_the_documented_shapes(example):
    sim = example.PointMass(steps=8, num_features=3)
    assert isinstance(sim, EpisodeSource)
    td = sim.episode(torch.zeros(4, 5, 2, 3, dtype=torch.float64))
    assert td.batch_size == (4, 5, 8) and td["action"].shape == (4, 5, 8, 2) and td["features"].shape == (4, 5, 8, 3)
    # at rest at the origin: the first target (1, 1) is sqrt(2) away
    assert torch.allclose(td["next", "reward"][..., 0, 0], torch.exp(-torch.tensor(2.0, dtype=torch.float64).sqrt()))


def test_every_algorithm_learns_through_a_batched_source_that_is_not_the_arm(example, tmp_path):
    algos = installed(ALGORITHMS)
    cfg = RunConfig(algos=algos, trials=2, iterations=10, rollouts=10, elites=5, latent_dim=1, init_variance=4.0)
    results = run_task(example.make_task(), cfg, tmp_path, progress=False)
    assert list(results["algorithms"]) == algos
    for name, entry in results["algorithms"].items():
        start, final = entry["return_mean"][0], entry["return_mean"][-1]
        # from rest the mean policy scores 3.78 of 20; after ten updates every algorithm scored 8.0 to 10.7
        assert final > 7.0 > start, (name, start, final)
