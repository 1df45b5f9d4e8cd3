"""Algorithms side by side in worker processes (``run_task(workers=N)``): the same results as
one process, the hook's state gathered, a worker's failure recorded and resumed from its own
checkpoint."""

import json
from functools import partial
from pathlib import Path

import pytest
import torch

from tests.helpers import strip_seconds
from torch_pepper.experiment import IterationHook, RunConfig, run_task
from torch_pepper.experiment.storage import part_path
from torch_pepper.tasks.arm import FinalMeans, make_task

torch.set_num_threads(1)


def config(**kw):
    return RunConfig(**dict(dict(algos=["pepper", "cmaes", "power-full"], trials=3, iterations=8, rollouts=8, elites=4,
                                 latent_dim=2, init_variance=0.01, checkpoint_every=0.0), **kw))


class CrashOnce(FinalMeans):
    """The simulator dies once, at ``algo``'s iteration ``at`` (a file marks that it did)."""

    def __init__(self, iterations, trials, algo, at, marker):
        super().__init__(iterations, trials)
        self.algo, self.at, self.marker = algo, at, Path(marker)

    def __call__(self, algo, iteration, search, td):
        super().__call__(algo, iteration, search, td)
        if algo == self.algo and iteration == self.at and not self.marker.exists():
            self.marker.touch()
            raise RuntimeError("simulator died")


def run(out, cfg, hook, workers, resume=False):
    build = partial(make_task, num_joints=5, on_iteration=hook)
    return run_task(build(), cfg, out, progress=False, workers=workers, make_task=build, resume=resume)


def test_workers_give_the_results_of_one_process_and_gather_the_hook(tmp_path):
    cfg = config()
    one, many = FinalMeans(cfg.iterations, cfg.trials), FinalMeans(cfg.iterations, cfg.trials)
    serial = run(tmp_path / "one", cfg, one, workers=1)
    parallel = run(tmp_path / "two", cfg, many, workers=2)
    assert strip_seconds(parallel) == strip_seconds(serial)
    assert list(parallel["algorithms"]) == cfg.algos  # the configuration's order, not the order they ended
    assert set(many.means) == set(cfg.algos)
    for algo in cfg.algos:
        assert torch.equal(many.means[algo], one.means[algo])
    assert not list((tmp_path / "two").glob("checkpoint.*.pt"))  # the workers' parts are gone once merged


@pytest.mark.parametrize("algo", ["power-full", "cmaes"])
def test_a_failing_worker_leaves_its_record_and_resumes_from_its_own_checkpoint(tmp_path, algo):
    cfg = config()
    full = run(tmp_path / "full", cfg, FinalMeans(cfg.iterations, cfg.trials), workers=1)
    hook = CrashOnce(cfg.iterations, cfg.trials, algo, 5, tmp_path / "died")
    with pytest.raises(RuntimeError, match="simulator died"):
        run(tmp_path / "cut", cfg, hook, workers=2)
    res = json.loads((tmp_path / "cut" / "results.json").read_text())
    assert res["error"] == "RuntimeError: simulator died"
    cut = res["algorithms"][algo]
    assert cut["partial"] is True and cut["iterations_done"] == 4 and len(cut["return_mean"]) == 5
    # cmaes's learners are independent: its trials ran as two ranges, each checkpointed apart
    parts = ["checkpoint.power-full.pt"] if algo == "power-full" else ["checkpoint.cmaes.0-2.pt", "checkpoint.cmaes.2-3.pt"]
    assert any((tmp_path / "cut" / name).is_file() for name in parts)
    resumed = run_task(make_task(num_joints=5, on_iteration=hook), cfg, tmp_path / "cut", progress=False,
                       resume=True, workers=2, make_task=partial(make_task, num_joints=5, on_iteration=hook))
    assert strip_seconds(resumed) == strip_seconds(full)
    assert hook.marker.exists() and set(hook.means) == set(cfg.algos)


def test_an_unreadable_worker_checkpoint_is_discarded_and_its_unit_runs_again(tmp_path):
    """A part a worker left (here ``cmaes``'s, beside a run stopped in ``pepper``; a range's,
    ``checkpoint.cmaes.0-2.pt``, is read the same way), truncated after a kill: the resume
    warns once, deletes it and runs that unit from the start."""
    cfg = config(algos=["pepper", "cmaes"], iterations=3)
    full = run(tmp_path / "full", cfg, FinalMeans(cfg.iterations, cfg.trials), workers=1)
    hook = CrashOnce(cfg.iterations, cfg.trials, "pepper", 2, tmp_path / "died")
    with pytest.raises(RuntimeError, match="simulator died"):
        run(tmp_path / "cut", cfg, hook, workers=1)
    part = part_path(tmp_path / "cut", "cmaes")
    torch.save({"algo": "cmaes", "iteration": 1}, part)
    part.write_bytes(part.read_bytes()[:100])  # truncated: torch's zip reader fails on it
    with pytest.warns(RuntimeWarning, match=f"{part.name} is truncated.*discarded") as caught:
        resumed = run(tmp_path / "cut", cfg, hook, workers=1, resume=True)
    assert len([w for w in caught if "discarded" in str(w.message)]) == 1 and not part.exists()
    assert strip_seconds(resumed) == strip_seconds(full)


class Keeps(IterationHook):
    def __call__(self, algo, iteration, search, td):
        pass

    def state_dict(self):
        return {"kept": 1}


def test_workers_refuse_what_they_cannot_run(tmp_path):
    with pytest.raises(ValueError, match="make_task"):
        run_task(make_task(num_joints=5), config(), tmp_path, progress=False, workers=2)
    with pytest.raises(ValueError, match="no merge"):
        run(tmp_path, config(), Keeps(), workers=2)
