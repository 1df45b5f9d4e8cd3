"""The NAO task (``tasks/nao.py``): its env adapter, the success rule and counts, a short
learning run."""

from __future__ import annotations

import pytest
import torch

from tests.helpers import DEFAULTS
from torch_pepper.envs.nao import (
    LIFT_HEIGHT,
    SUCCESS_SECONDS,
    succeeded,
)
from torch_pepper.search import episode_returns, make_search
from torch_pepper.tasks import nao as nao_task

torch.set_num_threads(1)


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
    # a run stopped before it wrote "successes" (interrupted) is counted from its success_mean;
    # one with neither has nothing to draw
    stopped = [{"config": {"seed": 2, "trials": 10, "rollouts": 20}, "algorithms": {"pepper": dict(entry)}}]
    assert plot_successes(stopped, tmp_path / "v.png").stat().st_size > 5_000
    with pytest.raises(ValueError, match="none of these runs has per-iteration success counts"):
        plot_successes([{"config": stopped[0]["config"], "algorithms": {"pepper": {}}}], tmp_path / "w.png")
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
