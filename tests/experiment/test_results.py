"""The numbers of ``results.json`` (``experiment/results.py``)."""

import statistics

import pytest
import torch

from torch_pepper.experiment import merge_trials
from torch_pepper.experiment.results import stats

torch.set_num_threads(1)


def test_a_split_algorithms_seconds_are_wall_time():
    """Its trial ranges run side by side: the slowest range's time, not their sum."""
    parts = [{"per_trial": {"return": [[1.0, 2.0]]}, "final": {"return": [1.0, 2.0]}, "seconds": 3.0},
             {"per_trial": {"return": [[4.0]]}, "final": {"return": [4.0]}, "seconds": 2.0}]
    entry = merge_trials(parts)
    assert entry["seconds"] == 3.0 and entry["return_mean"] == [7.0 / 3] and entry["final"]["return"] == [1.0, 2.0, 4.0]


def test_stats_are_the_mean_and_the_sample_standard_deviation():
    x = [1.0, 2.0, 4.0, 8.5]
    mean, std = stats(torch.tensor(x, dtype=torch.float32))
    assert mean == pytest.approx(statistics.mean(x), rel=1e-15)
    assert std == pytest.approx(statistics.stdev(x), rel=1e-12)  # n - 1, not n
    assert stats(torch.tensor([3.5])) == (3.5, 0.0)  # one trial: no spread
    # float64 whatever the input: 0.1f's exact value, not the float32 sum's rounding
    assert stats(torch.tensor([0.1, 0.2], dtype=torch.float32))[0] == float(
        torch.tensor([0.1, 0.2], dtype=torch.float32).double().mean())


def test_merging_the_entries_of_trial_ranges_equals_the_entry_of_all_trials():
    g = torch.Generator().manual_seed(0)
    trials, iterations = 5, 4
    values = {"return": torch.randn(iterations, trials, generator=g, dtype=torch.float64),
              "error": torch.rand(iterations, trials, generator=g, dtype=torch.float64)}
    latent = torch.randint(1, 4, (iterations, trials), generator=g).double()  # each trial's latent dims

    def entry(lo, hi, seconds):
        """A range's entry, as a run of trials lo..hi-1 records it."""
        return {"per_trial": {k: v[:, lo:hi].tolist() for k, v in values.items()},
                "final": {k: v[-1, lo:hi].tolist() for k, v in values.items()},
                "latent_dim": latent[:, lo:hi].mean(-1).tolist(), "credit": "features", "seconds": seconds}

    merged = merge_trials([entry(0, 2, 4.0), entry(2, 3, 9.0), entry(3, 5, 1.5)])
    for k, v in values.items():  # all trials at once: the statistics of each iteration's 5 values
        assert merged[f"{k}_mean"] == [stats(v[it])[0] for it in range(iterations)], k
        assert merged[f"{k}_std"] == [stats(v[it])[1] for it in range(iterations)], k
        assert merged[f"{k}_std"] != [float(v[it].std(correction=0)) for it in range(iterations)], k
    assert merged["final"] == {k: v[-1].tolist() for k, v in values.items()}
    # the mean latent dimension over all trials: the ranges' means weighted by their sizes
    assert merged["latent_dim"] == pytest.approx(latent.mean(-1).tolist(), rel=1e-12)
    assert merged["latent_dim"] != pytest.approx(
        [sum(x) / 3 for x in zip(*(entry(lo, hi, 0)["latent_dim"] for lo, hi in ((0, 2), (2, 3), (3, 5))))])
    assert merged["seconds"] == 9.0 and merged["credit"] == "features"
    assert set(merged) == {"return_mean", "return_std", "error_mean", "error_std", "final", "latent_dim", "seconds",
                           "credit"}
