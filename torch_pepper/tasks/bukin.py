"""Sec. 4.3: PePPER on the sixth Bukin function, and the Fig. 4.10 picture.

Setup (the thesis's): d = 2, p = 1, phi = 1, T = 1; 20 samples, 5 best, 100 iterations, n = 1,
10 trials; each trial's initial mean uniform in x in [-15, -5], y in [-3, 3].

The documented choices beyond the thesis -- the reward's ``lambda = 0.01``, ``s0 = 4`` and
the variance floor ``1e-28`` -- are the command's defaults, ``TASKS["bukin"].defaults``
(:mod:`torch_pepper.tasks`), where their measurements are given.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..envs.bukin import BUKIN_OPTIMUM, BukinEnv, bukin6
from ..experiment import IterationHook, Task
from . import TASKS

#: iterations shown in the Fig. 4.10 panels
PANELS = (1, 2, 3, 5, 10, 25, 50, 100)


def initial_means(trials: int, g: torch.Generator) -> Tensor:
    """``(trials, 2, 1)``: x uniform in [-15, -5], y uniform in [-3, 3]."""
    x = -15.0 + 10.0 * torch.rand(trials, generator=g)
    y = -3.0 + 6.0 * torch.rand(trials, generator=g)
    return torch.stack([x, y], -1).unsqueeze(-1)


def ridge_angle_deg(xy: Tensor, direction: Tensor) -> Tensor:
    """Angle (deg, 0..90) between ``direction`` ``(*S, 2)`` and the ridge ``y = 0.01 x^2``'s
    tangent ``(1, 0.02 x)`` at ``xy`` ``(*S, 2)``.

    >>> float(ridge_angle_deg(torch.tensor([-10.0, 1.0]), torch.tensor([1.0, -0.2])))
    0.0
    """
    tangent = torch.stack([torch.ones_like(xy[..., 0]), 0.02 * xy[..., 0]], -1)
    cos = (tangent * direction).sum(-1).abs() / (tangent.norm(dim=-1) * direction.norm(dim=-1))
    return torch.rad2deg(torch.arccos(cos.clamp(max=1.0)))


def metrics(td, search) -> dict[str, Tensor]:
    xy = td["action"][..., 0, 0, :]  # the mean: (*B, 2)
    opt = torch.tensor(BUKIN_OPTIMUM, dtype=xy.dtype, device=xy.device)
    out = {"distance": (xy - opt).norm(dim=-1), "f": bukin6(xy), "x": xy[..., 0], "y": xy[..., 1]}
    direction = search.principal_direction  # (*B, 2) or None
    if direction is not None:
        out["angle_deg"] = ridge_angle_deg(xy, direction)
    return out


class Fig410Recorder(IterationHook):
    """Keeps what Fig. 4.10 shows for one trial: mean, principal direction, selected samples
    (checkpointed by the runner, so a resumed run draws the same figures)."""

    def __init__(self, trial: int = 0, elites: int = 5) -> None:
        self.trial, self.elites = trial, elites
        self.frames: dict[str, dict[int, dict]] = {}

    def state_dict(self) -> dict:
        return {"frames": self.frames}

    def load_state_dict(self, state: dict) -> None:
        self.frames = state["frames"]

    def merge(self, algo: str, state: dict, trials: tuple[int, int] | None = None) -> None:
        # a copy that ran trials lo..hi-1 saw trial lo as its learner 0: it drew this trial
        # only if lo is 0 (this recorder's trial is one of the first range's)
        if algo in state["frames"] and (trials is None or (trials[0] == 0 and self.trial < trials[1])):
            self.frames[algo] = state["frames"][algo]

    def __call__(self, algo: str, iteration: int, search, td) -> None:
        if iteration not in PANELS:
            return
        r = td[("next", "reward")][self.trial, :, 0, 0]
        samples = td["action"][self.trial, :, 0, :]
        best = samples[r.topk(min(self.elites, r.numel())).indices]
        direction = search.principal_direction
        self.frames.setdefault(algo, {})[iteration] = {
            "mean": search.mean[self.trial, :, 0].tolist(),
            "direction": None if direction is None else direction[self.trial].tolist(),
            "samples": best.tolist(),
        }


def make_task(recorder: Fig410Recorder | None = None, device="cpu") -> Task:
    return Task(
        name="bukin",
        env=BukinEnv(device=device, dtype=torch.float64),
        action_dim=2,
        feature_dim=1,
        metrics=metrics,
        mean0=initial_means,
        on_iteration=recorder,
        # float64: on the ridge, float32 rounding of y - 0.01 x^2 alone gives f ~ 0.03
        dtype=torch.float64,
    )


def run(cfg, out, *, progress: bool = True, resume: bool = False, logger=None, cluster: str | None = None) -> dict:
    """``torch-pepper bukin``: results.json, ``fig410_<algo>.png`` and (if the latent dim
    changed) latent_dim.png in ``out``, all written after the run, also on a resume.

    ``cfg.temperature`` is lambda (None: ``TASKS["bukin"].defaults["temperature"]``).
    ``logger``: a torchrl logger of the per-iteration metrics (:mod:`torch_pepper.experiment.loggers`), or None.
    ``cluster``: the algorithms (and trial ranges) as Ray tasks on that cluster.
    """
    from functools import partial
    from pathlib import Path

    from ..experiment import run_task

    recorder = Fig410Recorder(trial=0, elites=cfg.elites)
    if cfg.temperature is None:
        cfg.temperature = TASKS["bukin"].defaults["temperature"]
    build = partial(make_task, Fig410Recorder(trial=0, elites=cfg.elites), device=cfg.device)
    results = run_task(make_task(recorder, device=cfg.device), cfg, Path(out),
                       progress=progress, resume=resume, logger=logger, make_task=build, cluster=cluster)
    from ..plotting import plot_fig410, plot_latent_dims

    plot_latent_dims(results, Path(out) / "latent_dim.png")
    for algo, frames in recorder.frames.items():
        plot_fig410(frames, Path(out) / f"fig410_{algo}.png", title=f"{algo} on the sixth Bukin function (trial 0)")
    return results
