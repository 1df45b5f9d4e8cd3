"""The numbers of ``results.json``: per-iteration statistics over trials (:func:`stats`),
the entry of all trials rebuilt from the entries of trial ranges (:func:`merge_trials`), and
the run's configuration as it is recorded (:func:`config_dict`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import torch
from torch import Tensor

from .config import RunConfig

__all__ = ["config_dict", "log_entry", "merge_trials", "stats"]


def stats(x: Tensor) -> tuple[float, float]:
    """The mean and the sample standard deviation (0 for one value) of ``x``, in float64.

    >>> stats(torch.tensor([1.0, 3.0]))
    (2.0, 1.4142135623730951)
    """
    x = x.double()
    std = x.std(correction=1) if x.numel() > 1 else torch.zeros(())
    return float(x.mean()), float(std)


def config_dict(cfg: RunConfig) -> dict:
    """``cfg`` as the checkpoint records it (and a resume compares it): plain lists and dicts."""
    d = asdict(cfg)
    d["algos"] = list(d["algos"])
    return d


def merge_trials(parts: Sequence[dict]) -> dict[str, Any]:
    """The results entry of all trials from the entries of consecutive trial ranges
    (:func:`~torch_pepper.experiment.run_algorithm` with ``trials=...``, in trial order): the
    same numbers as one run of all of them. ``seconds`` is wall time, the slowest range's:
    the ranges run side by side."""
    entry: dict[str, Any] = {}
    for k in parts[0]["per_trial"]:
        iterations = len(parts[0]["per_trial"][k])
        moments = [stats(torch.tensor([x for part in parts for x in part["per_trial"][k][it]], dtype=torch.float64))
                   for it in range(iterations)]
        entry[f"{k}_mean"] = [mu for mu, _ in moments]
        entry[f"{k}_std"] = [sd for _, sd in moments]
    entry["final"] = {k: [x for part in parts for x in part["final"][k]] for k in parts[0]["final"]}
    entry["seconds"] = max(part["seconds"] for part in parts)
    if "latent_dim" in parts[0]:  # a mean over trials: weighted by each range's trials
        sizes = [len(part["final"]["return"]) for part in parts]
        entry["latent_dim"] = [sum(n * part["latent_dim"][it] for n, part in zip(sizes, parts)) / sum(sizes)
                               for it in range(len(parts[0]["latent_dim"]))]
    if "credit" in parts[0]:
        entry["credit"] = parts[0]["credit"]
    return entry


def log_entry(logger, algo: str, entry: dict) -> None:
    """Every per-iteration mean curve of ``entry`` to a torchrl ``logger`` (an algorithm that
    ran in another process, whose logger could not write while it ran)."""
    for key, values in entry.items():
        if key.endswith("_mean") and isinstance(values, list):
            for it, value in enumerate(values):
                logger.log_scalar(f"{algo}/{key}", value, step=it)
