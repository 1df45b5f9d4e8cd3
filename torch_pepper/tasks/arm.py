"""Sec. 4.1: the 26-joint planar arm tracking an ellipse; Fig. 4.1, 4.3 and 4.4.

Protocol (the thesis's): 26 joints, 50 steps, 19 Gaussian features (variance 3,
spacing 3), 50 rollouts, the 25 best, 200 iterations, n = 11, 30 trials, every algorithm
starting from M = 0 (all joints at zero) with the same initial exploration, 15 deg^2 per
parameter. The reward is ``exp(-distance)`` per step (Eq. 4.2), so a return is at most 50.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import torch

from ..envs.arm import ArmTrackingEnv
from ..plotting import plot_arm, plot_curves, plot_latent_dims, plot_pairs, results_table
from ..experiment import IterationHook, Task, run_task
from ..experiment.storage import atomic_save

__all__ = ["make_task", "run"]


def metrics(td, search) -> dict[str, torch.Tensor]:
    """``error``: the mean end-effector distance to the target over the episode."""
    return {"error": td["next", "distance"][..., 0, :, 0].mean(-1)}


class FinalMeans(IterationHook):
    """Keeps each algorithm's final means ``(*B, d, p)`` (for the Fig. 4.1 drawing;
    checkpointed by the runner, so a resumed run draws the same figure)."""

    def __init__(self, iterations: int, trials: int) -> None:
        self.iterations, self.trials, self.means = iterations, trials, {}

    def state_dict(self) -> dict:
        return {"means": self.means}

    def load_state_dict(self, state: dict) -> None:
        self.means = state["means"]

    def merge(self, algo: str, state: dict, trials: tuple[int, int] | None = None) -> None:
        means = state["means"].get(algo)
        if means is None or trials is None:
            if means is not None:
                self.means[algo] = means
            return
        full = self.means.get(algo)
        if full is None or full.shape[0] != self.trials:
            full = self.means[algo] = means.new_zeros(self.trials, *means.shape[1:])
        full[trials[0]:trials[1]] = means

    def __call__(self, algo, iteration, search, td) -> None:
        if iteration == self.iterations:
            self.means[algo] = search.mean.detach().clone()


def make_task(*, device="cpu", num_joints: int = 26, on_iteration=None) -> Task:
    env = ArmTrackingEnv(num_joints=num_joints, horizon=50, num_features=19, device=device)
    # The arm is kinematic: the reward at a step depends on that step's joint angles alone,
    # so pepper-adaptive credits each step by the rewards of the steps its features drive.
    return Task(name="arm", env=env, action_dim=num_joints, feature_dim=19, metrics=metrics,
                on_iteration=on_iteration, credit="features")


def run(cfg, out, *, progress: bool = True, resume: bool = False, logger=None, workers: int = 1,
        cluster: str | None = None) -> dict:
    """``torch-pepper arm``: results.json, curves.png, pairs.png, table.md, arm.png (and
    latent_dim.png if a latent dim changed) in ``out``. The figures and the table are drawn
    after each algorithm (to watch a long run) and all again at the end, also on a resume.

    ``logger``: a torchrl logger of the per-iteration metrics (:mod:`torch_pepper.experiment.loggers`), or None.
    ``workers``: processes running the algorithms side by side (the results equal one
    process's; see :func:`~torch_pepper.experiment.run_task`). ``cluster``: the same units
    as Ray tasks on that cluster (``"ray"``, ``"auto"``, ``"ray://HOST:PORT"``).
    """
    out = Path(out)
    finals = FinalMeans(cfg.iterations, cfg.trials)
    build = partial(make_task, device=cfg.device, on_iteration=FinalMeans(cfg.iterations, cfg.trials))
    task = make_task(device=cfg.device, on_iteration=finals)

    def figures(results: dict) -> None:
        plot_curves(results, out / "curves.png", ylabel="return of the mean policy (max 50)")
        plot_pairs(results, out / "pairs.png")
        plot_latent_dims(results, out / "latent_dim.png")
        table = results_table(results)
        atomic_save(lambda p: Path(p).write_text(table), out / "table.md")

    def progress_figures(results: dict) -> None:  # the last algorithm's are drawn below
        if len(results["algorithms"]) < len(cfg.algos):
            figures(results)

    results = run_task(task, cfg, out, progress=progress, logger=logger, after_each=progress_figures,
                       resume=resume, workers=workers, make_task=build, cluster=cluster)
    figures(results)
    lead = "pepper" if "pepper" in finals.means else next(iter(finals.means), None)
    if lead is not None:
        ret = torch.tensor(results["algorithms"][lead]["final"]["return"])
        best = int(ret.argmax())
        plot_arm(task.env, finals.means[lead][best], out / "arm.png",
                 title=f"{lead}, best of {cfg.trials} trials after {cfg.iterations} iterations")
    return results
