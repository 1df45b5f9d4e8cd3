"""Sec. 4.3: PePPER on the sixth Bukin function, and the Fig. 4.10 picture.

Setup (DESIGN): d = 2, p = 1, phi = 1, T = 1; 20 samples, 5 best, 100 iterations, n = 1,
10 trials; each trial's initial mean uniform in x in [-15, -5], y in [-3, 3].

Documented choices (measured over 10 trials, seed 0, see the CHANGELOG/README):
- reward ``exp(-lambda f)`` with ``lambda = 0.01`` (:data:`TEMPERATURE`), through the
  library's log-space transform: within the 5 elites the weights then still tell samples
  apart on the ridge (f differences of ~1-100), without collapsing onto the single best one.
- initial exploration ``s0 = 4`` per coordinate (:data:`INIT_VARIANCE`, std 2): the start is
  up to ~5 away from the ridge, and top-k EM shrinks the exploration geometrically, so a
  smaller start (s0 = 1) leaves 1-3 of 10 trials stuck off the ridge (f ~ 50-150) in float64
  runs of seeds 0-2, while s0 = 4 puts the mean on the ridge in all of them (median f 0.10,
  0.18, 0.42; W aligned within 10 deg in 10/10 trials each).
- variance floor ``1e-12`` (:data:`VARIANCE_FLOOR`): on the ridge ``f = 100 sqrt(|dy|)``, so
  ``f(mean) < 0.5`` needs the exploration across the ridge to reach ``|dy| ~ 1e-5``; the
  library's default floor 1e-6 (std 1e-3) would hold f near 3.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..envs.bukin import BUKIN_OPTIMUM, BukinEnv, bukin6
from ..runner import Task

TEMPERATURE = 0.01
INIT_VARIANCE = 4.0
VARIANCE_FLOOR = 1e-12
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


def principal_direction(search) -> Tensor | None:
    """``(*B, 2)``: W's first column (PePPER), or the top eigenvector of CMA-ES's covariance."""
    policy = getattr(search, "policy", None)
    if policy is not None and hasattr(policy, "W"):
        return policy.W.detach()[..., :, 0]
    if hasattr(search, "es"):
        vecs = []
        for es in search.es:
            C = torch.as_tensor(es.sm.covariance_matrix if hasattr(es.sm, "covariance_matrix") else es.C)
            vecs.append(torch.linalg.eigh(C).eigenvectors[:, -1])
        return torch.stack(vecs).to(search.mean.dtype)
    return None


def metrics(td, search) -> dict[str, Tensor]:
    xy = td["action"][..., 0, 0, :]  # the mean: (*B, 2)
    opt = torch.tensor(BUKIN_OPTIMUM, dtype=xy.dtype, device=xy.device)
    out = {"distance": (xy - opt).norm(dim=-1), "f": bukin6(xy), "x": xy[..., 0], "y": xy[..., 1]}
    direction = principal_direction(search)
    if direction is not None:
        out["angle_deg"] = ridge_angle_deg(xy, direction)
    return out


class Fig410Recorder:
    """Keeps what Fig. 4.10 shows for one trial: mean, principal direction, selected samples."""

    def __init__(self, trial: int = 0, elites: int = 5) -> None:
        self.trial, self.elites = trial, elites
        self.frames: dict[str, dict[int, dict]] = {}

    def state_dict(self) -> dict:
        return {"frames": self.frames}

    def load_state_dict(self, state: dict) -> None:
        self.frames = state["frames"]

    def __call__(self, algo: str, iteration: int, search, td) -> None:
        if iteration not in PANELS:
            return
        r = td[("next", "reward")][self.trial, :, 0, 0]
        samples = td["action"][self.trial, :, 0, :]
        best = samples[r.topk(min(self.elites, r.numel())).indices]
        direction = principal_direction(search)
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
        temperature=TEMPERATURE,
        on_iteration=recorder,
        # float64: on the ridge, float32 rounding of y - 0.01 x^2 alone gives f ~ 0.03
        dtype=torch.float64,
    )


def run(cfg, out, *, progress: bool = True, resume: bool = False) -> dict:
    """``torch-pepper bukin``: results.json and ``fig410_<algo>.png`` in ``out``.

    ``cfg.extra["temperature"]`` is lambda (default :data:`TEMPERATURE`).
    """
    from pathlib import Path

    from ..runner import run_task

    recorder = Fig410Recorder(trial=0, elites=cfg.elites)
    task = make_task(recorder, device=cfg.device)
    task.temperature = cfg.extra.setdefault("temperature", TEMPERATURE)
    results = run_task(task, cfg, Path(out), progress=progress, resume=resume)
    from ..plotting import plot_fig410, plot_latent_dims

    plot_latent_dims(results, Path(out) / "latent_dim.png")
    for algo, frames in recorder.frames.items():
        plot_fig410(frames, Path(out) / f"fig410_{algo}.png", title=f"{algo} on the sixth Bukin function (trial 0)")
    return results
