"""What a study costs per rollout on an SQLite file: ask + tell + the update (amortised over
its ``H`` rollouts; a robot's loop, ``tell(..., ask_next=True)``: one call a rollout),
against the same search run in memory (``search.ask()`` / ``search.tell(td)`` with the same
rewards) in the same process.

Two sizes: NAO's 52 parameters (d = 26, p = 2, T = 5, H = 20) and the arm's 494 (d = 26,
p = 19, T = 50, H = 50), ``pepper-adaptive``. Each is driven for ``--rollouts`` rollouts by one
process; reported: the mean time per rollout over the first 100 and over the last 100 (the
storage grows with every trial: the later ones must not cost much more), the overhead per
rollout (study minus in memory) and the ratio study / in memory.

Goals: at most 25 ms per rollout for NAO's size, 100 ms for the arm's, the last 100
within 2x of the first 100.

    python benchmarks/study.py [--rollouts 2000] [--sizes nao,arm] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torch_pepper.study import PolicyStudy, StudySpec

SIZES = {
    "nao": dict(action_dim=26, steps=5, bases=2, rollouts=20, feature_variance=2.0, feature_spacing=4.0),
    "arm": dict(action_dim=26, steps=50, bases=19, rollouts=50, latent_dim=11),
}


def rewards(actions: torch.Tensor) -> torch.Tensor:
    """``(*S, T, d)`` -> ``(*S, T)``: a made-up task (minus the distance to a posture)."""
    return -(actions - 0.1).square().sum(-1)


def in_memory(spec: StudySpec, rollouts: int) -> float:
    """Seconds per rollout of the plain search (ask, rewards, tell), no storage."""
    search = spec.build_search()
    H = spec.rollouts
    start = time.perf_counter()
    for _ in range(rollouts // H):
        theta = search.ask()[0]  # (H, d, p)
        search.tell(spec.rollout_data(theta, rewards(spec.actions(theta))))
    return (time.perf_counter() - start) / (rollouts // H * H)


def in_study(spec: StudySpec, rollouts: int, folder: Path, name: str) -> tuple[list[float], float]:
    """Seconds of every rollout (ask, rewards, tell) of a study on an SQLite file, and this
    process's CPU seconds per rollout (steadier than wall time on a machine shared with others)."""
    study = PolicyStudy.create(name, spec, f"sqlite:///{folder}/{name}.db")
    times, cpu = [], time.process_time()
    r = study.ask().to_json()
    for _ in tqdm(range(rollouts), desc=name, leave=False):
        t0 = time.perf_counter()
        if r is None:
            r = study.ask().to_json()
        told = study.tell(r["id"], rewards(torch.tensor(r["actions"])).tolist(), ask_next=True)
        r = told["next"]
        times.append(time.perf_counter() - t0)
    return times, (time.process_time() - cpu) / rollouts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rollouts", type=int, default=2000)
    p.add_argument("--sizes", default="nao,arm")
    p.add_argument("--out", type=Path, default=None, help="folder for the SQLite files (default: a temp dir)")
    args = p.parse_args()
    torch.set_num_threads(1)
    folder = args.out or Path(tempfile.mkdtemp(prefix="study-bench-"))
    report = {}
    for size in args.sizes.split(","):
        spec = StudySpec(**SIZES[size])
        plain = in_memory(spec, min(args.rollouts, 20 * spec.rollouts))
        times, cpu = in_study(spec, args.rollouts, folder, size)
        first, last = sum(times[:100]) / 100, sum(times[-100:]) / 100
        mean = sum(times) / len(times)
        report[size] = {"parameters": spec.action_dim * spec.bases, "rollouts": args.rollouts,
                        "ms_first_100": 1e3 * first, "ms_last_100": 1e3 * last, "ms_mean": 1e3 * mean,
                        "cpu_ms_mean": 1e3 * cpu,
                        "ms_in_memory": 1e3 * plain, "ms_overhead": 1e3 * (mean - plain),
                        "ratio_to_in_memory": mean / plain, "last_over_first": last / first}
        r = report[size]
        print(f"{size} ({r['parameters']} parameters, H={spec.rollouts}): {r['ms_mean']:.1f} ms a rollout "
              f"({r['cpu_ms_mean']:.1f} ms CPU; first 100: {r['ms_first_100']:.1f}, last 100: "
              f"{r['ms_last_100']:.1f}, x{r['last_over_first']:.2f}); "
              f"in memory {r['ms_in_memory']:.2f} ms; overhead {r['ms_overhead']:.1f} ms, "
              f"ratio {r['ratio_to_in_memory']:.0f}x", flush=True)
    import os

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
