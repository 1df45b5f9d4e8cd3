"""PePPER over the full arm protocol (30 trials x 200 iterations x 50 rollouts), batched.

Everything below runs in one process, on the same threads, so that the ratios compare like
with like:

- the baseline: the same trials run one at a time (a Python loop over trials);
- the batched run (the 30 trials as one tensor program), its wall time split into sampling
  (ask), kinematics + reward (env.episode of the rollouts and of the mean policy) and the EM
  update (tell), and its speed-up over the baseline;
- pycma's CMA-ES for the same number of rollout evaluations, as a multiple of the batched time.

The baseline and CMA-ES run a share of the protocol (--baseline-share) and are scaled up
linearly (their cost per iteration is constant); --baseline-share 1 runs them in full.

    python benchmarks/arm.py [--threads 1] [--baseline-share 0.1] [--iterations 200]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections import defaultdict

import torch

from torch_pepper.search import REGISTRY, SearchSettings
from torch_pepper.tasks.arm import make_task

TRIALS, ITERATIONS, H, K, N = 30, 200, 50, 25, 11
S0 = 15 * (torch.pi / 180) ** 2  # 15 deg^2 per parameter, in rad^2


def hardware() -> str:
    """The CPU's model name, core count and memory, e.g. ``"Intel(R) Xeon(R) ..., 2 cores, 24 GiB"``."""
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            name = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
        return f"{name}, {os.cpu_count()} cores, {gib:.0f} GiB"
    except (ValueError, OSError, AttributeError):  # sysconf names are POSIX-only
        return f"{name}, {os.cpu_count()} cores"


def run(algo: str, trials: int, iterations: int, env, seed: int = 0) -> dict[str, float]:
    """Seconds spent in each part of ``iterations`` ask/episode/tell rounds of ``trials`` learners."""
    entry = REGISTRY[algo]  # latent_dim for the algorithms that have one
    search = entry.build(SearchSettings(action_dim=26, feature_dim=19, batch_shape=(trials,), rollouts=H, elites=K,
                                        init_variance=S0, seed=seed), entry.options_from({"latent_dim": N}))
    t = defaultdict(float)
    for _ in range(iterations):
        t0 = time.perf_counter()
        theta = search.ask()
        t1 = time.perf_counter()
        td = env.episode(theta)
        t2 = time.perf_counter()
        search.tell(td)
        t3 = time.perf_counter()
        env.episode(search.mean.unsqueeze(-3))  # evaluate the mean policy, as the runner does
        t4 = time.perf_counter()
        t["sampling"] += t1 - t0
        t["kinematics"] += (t2 - t1) + (t4 - t3)
        t["update"] += t3 - t2
    t["total"] = sum(t.values())
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--baseline-share", type=float, default=0.1)
    ap.add_argument("--iterations", type=int, default=ITERATIONS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from threadpoolctl import threadpool_limits

    threadpool_limits(args.threads)  # numpy's BLAS (pycma) as well
    torch.set_flush_denormal(True)
    iterations, share = args.iterations, args.baseline_share
    env = make_task().env
    run("pepper", TRIALS, 3, env)  # warm-up

    n_loop = max(1, round(TRIALS * share))
    loop = sum(run("pepper", 1, iterations, env, seed=s)["total"] for s in range(n_loop)) * TRIALS / n_loop
    batched = run("pepper", TRIALS, iterations, env)
    its = max(1, round(iterations * share))
    cma = run("cmaes", TRIALS, its, env)["total"] * iterations / its

    total = batched["total"]
    print(f"PePPER, {TRIALS} trials x {iterations} iterations x {H} rollouts (26 joints, 19 features, n = {N})")
    print(f"  {hardware()}; {args.threads} thread(s); torch {torch.__version__}")
    print(f"  baseline, one trial at a time {loop:7.2f} s"
          f"{'' if n_loop == TRIALS else f'   (scaled from {n_loop} trials)'}")
    print(f"  batched                       {total:7.2f} s   {loop / total:5.1f}x faster than the baseline")
    for part in ("sampling", "kinematics", "update"):
        print(f"    {part:27s} {batched[part]:7.2f} s   {100 * batched[part] / total:5.1f} %")
    print(f"  pycma CMA-ES                  {cma:7.2f} s   {cma / total:5.1f}x the batched time, same evaluations"
          f"{'' if its == iterations else f' (scaled from {its} iterations)'}")


if __name__ == "__main__":
    main()
