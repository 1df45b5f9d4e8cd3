"""A robot of the concurrency tests: asks, plays a made-up episode, tells, until the study
reaches its last iteration; one JSON line per told rollout into its log."""

from __future__ import annotations

import json

from torch_pepper.study import PolicyStudy, RolloutError

TARGET = (0.3, -0.2, 0.1)


def rewards(actions: list) -> list[float]:
    """``actions`` ``T x d`` -> ``T`` rewards, minus the squared distance to :data:`TARGET`."""
    return [-sum((a - b) ** 2 for a, b in zip(row, TARGET)) for row in actions]


def robot(url: str, name: str, iterations: int, lease: float, timeout: float, log: str) -> None:
    """Drive the study until its iteration ``iterations`` (run in a process of its own)."""
    study = PolicyStudy.open(name, url, lease=lease)
    with open(log, "a") as out:
        while study.progress()["iteration"] < iterations:
            try:
                r = study.ask(timeout=timeout, wait=timeout)
            except TimeoutError:
                continue
            if r.iteration >= iterations:
                break
            try:
                told = study.tell(r.id, rewards(r.actions))
            except RolloutError as exc:  # too slow: handed out again and told meanwhile
                told = {"late": r.id, "why": str(exc)}
            out.write(json.dumps(told) + "\n")
            out.flush()
