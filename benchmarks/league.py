"""Every algorithm on a suite of tasks: one summary table (each algorithm's normalised score
over the tasks and its rank on each), one table per task (mean +- standard error at each
task's checkpoints, and the rank) and one picture (each task's normalised score with 95 %
stratified-bootstrap intervals, and their mean over tasks, as rliable draws them).

    python benchmarks/league.py [--profile quick|full] [--algos all] [--tasks arm15,bukin,...]
                                [--out DIR]

Each task is one run of the command line into ``OUT/<profile>/<task>/`` (``results.json`` as
every run writes it; ``OUT`` by default ``torch-pepper/league`` in the system's temporary
folder, outside the checkout); a task whose run finished is read back, not rerun, so an interrupted league
continues where it stopped. The scores: the mean policy's return (arm, gym), the share of
trials whose mean policy succeeds (NAO), ``-log10 f`` at the mean (Bukin, where smaller
``f`` is better and its orders of magnitude are what differ). A task's normalised score maps the start (the initial mean policy's score, which
every algorithm shares) to 0 and the best algorithm's mean at the end to 1: the share of the
best improvement each algorithm made.

Profiles (2 cores, 24 GiB; every installed algorithm, seed 0):

- ``quick``: the arm at 5, 15 and 60 deg^2 (10 trials, 100 iterations), Bukin (10 trials),
  InvertedPendulum-v5 (3 trials, 20 iterations of 20 rollouts): 19.5 minutes.
- ``full``: the arm (30 trials, 200 iterations), Bukin (10 trials), NAO (10 trials, 30
  iterations), InvertedPendulum-v5 and Swimmer-v5 (10 trials), HalfCheetah-v5 (3 trials,
  100 iterations): about 20 hours, estimated from the per-algorithm seconds of the runs kept
  in ``docs/results/`` (NAO about 12 of them, HalfCheetah 5-6).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ARM_VARIANCES = {"arm5": 5.0, "arm15": 15.0, "arm60": 60.0}  # deg^2 per parameter


@dataclass(frozen=True)
class LeagueTask:
    """One task of the league: the command line after ``torch-pepper`` (without ``--algos``,
    ``--out``) and the iterations whose scores the table shows."""

    name: str
    command: tuple[str, ...]
    checkpoints: tuple[int, ...]
    score: str = "return"  # "return", "success" (NAO) or "f" (Bukin: -log10 f at the mean)


def _arm(name: str, trials: int, iterations: int, checkpoints: tuple[int, ...]) -> LeagueTask:
    s0 = ARM_VARIANCES[name] * (math.pi / 180) ** 2
    return LeagueTask(name, ("arm", "--trials", str(trials), "--iterations", str(iterations),
                             "--init-variance", f"{s0:.8f}"), checkpoints)


def _gym(env: str, trials: int, iterations: int, checkpoints: tuple[int, ...]) -> LeagueTask:
    return LeagueTask(env, ("gym", env, "--trials", str(trials), "--iterations", str(iterations), "--rollouts", "20"),
                      checkpoints)


PROFILES: dict[str, tuple[LeagueTask, ...]] = {
    "quick": (
        *(_arm(n, 10, 100, (19, 50, 100)) for n in ARM_VARIANCES),
        LeagueTask("bukin", ("bukin", "--trials", "10"), (100,), score="f"),
        _gym("InvertedPendulum-v5", 3, 20, (10, 20)),
    ),
    "full": (
        *(_arm(n, 30, 200, (19, 50, 100, 200)) for n in ARM_VARIANCES),
        LeagueTask("bukin", ("bukin", "--trials", "10"), (100,), score="f"),
        LeagueTask("nao", ("nao", "--trials", "10", "--iterations", "30"), (5, 30), score="success"),
        _gym("InvertedPendulum-v5", 10, 20, (10, 20)),
        _gym("Swimmer-v5", 10, 10, (5, 10)),
        _gym("HalfCheetah-v5", 3, 100, (50, 100)),
    ),
}


def run_task(task: LeagueTask, algos: str, out: Path) -> dict:
    """The task's ``results.json``, from a finished run in ``out`` or a new one."""
    results = out / "results.json"
    if results.exists():
        done = json.loads(results.read_text())
        if all(a in done["algorithms"] for a in done["config"]["algos"]):  # a finished run
            return done
    cmd = [sys.executable, "-m", "torch_pepper", *task.command, "--algos", algos, "--out", str(out), "--logger",
           "none", "--no-progress"]
    if (out / "checkpoint.pt").exists():
        cmd = [sys.executable, "-m", "torch_pepper", task.command[0], "--resume", str(out), "--no-progress"]
    print(" ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)
    return json.loads(results.read_text())


def final_scores(task: LeagueTask, entry: dict) -> np.ndarray:
    """Each trial's score after the last iteration ``(trials,)``."""
    final = entry["final"]
    if task.score == "f":
        return -np.log10(np.asarray(final["f"], dtype=float))
    if task.score == "success":
        from torch_pepper.tasks.nao import successes

        return np.asarray(successes(final), dtype=float)
    return np.asarray(final["return"], dtype=float)


def checkpoint_stats(task: LeagueTask, entry: dict, iteration: int, trials: int) -> tuple[float, float]:
    """Mean and standard error over the trials of the score at ``iteration`` (the last: from
    the per-trial finals; Bukin's start: ``-log10`` of the mean ``f``)."""
    if iteration == len(entry["return_mean"]) - 1:
        x = final_scores(task, entry)
        return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    if task.score == "f":
        if iteration != 0:
            raise ValueError(f"{task.name}: per-trial f is recorded after the last iteration only")
        return -math.log10(entry["f_mean"][0]), float("nan")
    mean, std = entry[f"{task.score}_mean"][iteration], entry[f"{task.score}_std"][iteration]
    return mean, std / math.sqrt(trials) if trials > 1 else float("nan")


def ranks(means: dict[str, float]) -> dict[str, int]:
    """Each algorithm's rank by its mean, 1 the best: one more than the algorithms above it, so
    ties share a rank."""
    return {a: 1 + sum(v > m for v in means.values()) for a, m in means.items()}


def table(tasks: list[LeagueTask], runs: dict[str, dict]) -> tuple[str, dict[str, dict[str, np.ndarray]], dict]:
    """The markdown table, every task's per-trial final scores by algorithm, and its start."""
    lines, finals, starts = [], {}, {}
    for task in tasks:
        res = runs[task.name]
        trials = int(res["config"]["trials"])
        algos = list(res["algorithms"])
        cells, last = {}, {}
        for a in algos:
            entry = res["algorithms"][a]
            cells[a] = [checkpoint_stats(task, entry, it, trials) for it in task.checkpoints]
            last[a] = final_scores(task, entry)
        finals[task.name] = last
        starts[task.name] = float(np.mean([checkpoint_stats(task, res["algorithms"][a], 0, trials)[0] for a in algos]))
        order = sorted(algos, key=lambda a: -cells[a][-1][0])
        rank = ranks({a: cells[a][-1][0] for a in algos})
        what = {"return": "return", "success": "share of trials succeeding", "f": "-log10 f at the mean"}[task.score]
        lines.append(f"\n**{task.name}** ({what}; mean +- standard error over {trials} trials; rank at the last)\n")
        lines.append("| algorithm | " + " | ".join(f"it. {c}" for c in task.checkpoints) + " | rank |")
        lines.append("|---|" + "---|" * (len(task.checkpoints) + 1))
        for a in order:
            vals = " | ".join(f"{m:.4g}" + ("" if math.isnan(se) else f" +- {se:.2g}") for m, se in cells[a])
            lines.append(f"| {a} | {vals} | {rank[a]} |")
    return "\n".join(lines) + "\n", finals, starts


def normalised(finals: dict[str, dict[str, np.ndarray]], starts: dict[str, float]) -> dict[str, dict[str, np.ndarray]]:
    """Per task, trial by trial: the start maps to 0, the best algorithm's final mean to 1."""
    out = {}
    for task, by_algo in finals.items():
        lo, hi = starts[task], max(x.mean() for x in by_algo.values())
        span = hi - lo if hi > lo else 1.0
        out[task] = {a: (x - lo) / span for a, x in by_algo.items()}
    return out


def bootstrap(scores: dict[str, dict[str, np.ndarray]], algo: str, reps: int = 2000, seed: int = 0):
    """The mean over tasks (each task weighted alike, whatever its number of trials) of the
    algorithm's mean normalised score, with its 95 % stratified-bootstrap interval (trials
    resampled within each task; Agarwal et al. 2021). Written here rather than taken from
    rliable, whose pinned ``arch`` dependency does not install on current Pythons; the
    method is its. Returns ``(point, low, high)``."""
    rng = np.random.default_rng(seed)
    per_task = [scores[t][algo] for t in scores if algo in scores[t]]
    point = float(np.mean([x.mean() for x in per_task]))
    draws = [np.mean([x[rng.integers(0, len(x), len(x))].mean() for x in per_task]) for _ in range(reps)]
    return point, float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def best_first(scores: dict[str, dict[str, np.ndarray]]) -> list[str]:
    """Every algorithm of ``scores``, by its normalised score averaged over the tasks, best first."""
    return sorted({a for t in scores for a in scores[t]}, key=lambda a: -bootstrap(scores, a, reps=1)[0])


def summary(scores: dict[str, dict[str, np.ndarray]], finals: dict[str, dict[str, np.ndarray]]) -> str:
    """The one table of the whole league: per algorithm, its normalised score averaged over
    the tasks with the 95 % interval of :func:`bootstrap`, and its rank on each task (by the
    final mean; ties share a rank), best first."""
    tasks = list(scores)
    by_task = {t: ranks({a: float(x.mean()) for a, x in finals[t].items()}) for t in tasks}
    lines = ["| algorithm | normalised score, mean over tasks (95 % interval) | "
             + " | ".join(f"rank: {t}" for t in tasks) + " |", "|---|---|" + "---|" * len(tasks)]
    for a in best_first(scores):
        m, lo, hi = bootstrap(scores, a)
        cells = [str(by_task[t][a]) if a in by_task[t] else "-" for t in tasks]
        lines.append(f"| {a} | {m:.2f} ({lo:.2f} to {hi:.2f}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def picture(scores: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(scores)
    algos = best_first(scores)
    fig, axes = plt.subplots(1, len(tasks) + 1, figsize=(2.1 * (len(tasks) + 1) + 1.5, 0.32 * len(algos) + 1.6),
                             sharey=True)
    y = np.arange(len(algos))[::-1]
    for ax, name in zip(axes, ["mean over tasks", *tasks]):
        for yi, a in zip(y, algos):
            if name == "mean over tasks":
                m, lo, hi = bootstrap(scores, a)
            elif a in scores[name]:
                m, lo, hi = bootstrap({name: scores[name]}, a)
            else:
                continue
            colour = "C3" if a.startswith("pepper") else "C0"
            ax.plot([lo, hi], [yi, yi], color=colour, lw=5, alpha=0.45, solid_capstyle="butt")
            ax.plot([m], [yi], "|", color=colour, ms=12, mew=2)
        ax.set_title(name, fontsize=9)
        ax.set_xlim(-0.2, 1.1)
        ax.grid(axis="x", alpha=0.3)
        ax.set_xlabel("normalised score")
    axes[0].set_yticks(y, algos)
    fig.suptitle("Every algorithm on every task: mean (tick) and 95 % stratified-bootstrap interval\n"
                 "0 = the initial policy, 1 = the best algorithm's final mean; left: the mean over tasks, "
                 "each task weighted alike", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    ap.add_argument("--algos", default="all")
    ap.add_argument("--tasks", default=None, help="comma-separated task names of the profile (default: all)")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir(), "torch-pepper", "league"),
                    help="folder of the runs, the table and the picture (default: %(default)s)")
    args = ap.parse_args()
    tasks = list(PROFILES[args.profile])
    if args.tasks:
        wanted = args.tasks.split(",")
        unknown = set(wanted) - {t.name for t in tasks}
        if unknown:
            raise SystemExit(f"unknown tasks {sorted(unknown)}; the {args.profile} profile has "
                             f"{', '.join(t.name for t in tasks)}")
        tasks = [t for t in tasks if t.name in wanted]
    out = args.out / args.profile
    runs = {t.name: run_task(t, args.algos, out / t.name) for t in tasks}
    text, finals, starts = table(tasks, runs)
    scores = normalised(finals, starts)
    text = summary(scores, finals) + text
    (out / "league.md").write_text(text)
    picture(scores, out / "league.png")
    print(text)
    print(f"table: {out / 'league.md'}; picture: {out / 'league.png'}")


if __name__ == "__main__":
    main()
