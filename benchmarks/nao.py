"""Time one NAO iteration (20 rollouts) in-process and with 1 and 2 worker processes.

    python benchmarks/nao.py [--rollouts 20] [--repeats 3] [--init-variance 0.01]

Each "iteration" is one ``episode`` call on ``rollouts`` parameter draws
``theta ~ N(0, s0)`` (s0 in rad^2 per entry), the cost of one PePPER iteration's sampling
(the EM update itself is negligible). Worker start-up is excluded (done once per run).
The same draws are used for every configuration, and the results are checked to be
bit-identical. The workers are :class:`~torch_pepper.envs.nao.NaoRolloutPool`'s own
processes, each running whole episodes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from torch_pepper.envs.nao import NaoOneLegEnv, NaoRolloutPool


def _time(fn, thetas):
    out, times = None, []
    for th in thetas:
        t0 = time.perf_counter()
        out = fn(th)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--init-variance", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{args.rollouts} rollouts per iteration, {os.cpu_count()} CPU cores")
    g = torch.Generator().manual_seed(args.seed)
    thetas = [torch.randn(args.rollouts, 26, 2, generator=g) * args.init_variance**0.5
              for _ in range(args.repeats)]

    env = NaoOneLegEnv([args.rollouts])
    t_in, all_in, ref = _time(env.episode, thetas)
    fallen = ref["next", "fallen"].any(-2).float().mean().item()
    print(f"in-process : {t_in:6.2f} s/iteration  (runs {', '.join(f'{t:.2f}' for t in all_in)}; "
          f"{fallen:.0%} of the last draw fell)")
    env.close()

    medians = {}
    for workers in (1, 2):
        with NaoRolloutPool(workers=workers) as pool:
            t0 = time.perf_counter()
            pool.start(args.rollouts)
            t_start = time.perf_counter() - t0
            med, runs, out = _time(pool.episode, thetas)
            same = all(torch.equal(ref[k], out[k]) for k in ref.keys(True, True))
            t0 = time.perf_counter()
            pool.episode(thetas[-1][:1])  # one mean policy: idle padded slots, no restart
            t_mean = time.perf_counter() - t0
        medians[workers] = med
        print(f"{workers} worker(s): {med:6.2f} s/iteration  (runs {', '.join(f'{t:.2f}' for t in runs)}; "
              f"start-up {t_start:.1f} s; one mean-policy episode {t_mean:.2f} s; "
              f"bit-identical to in-process: {same})")
    print(f"speed-up of 2 workers over 1: {medians[1] / medians[2]:.2f}x")


if __name__ == "__main__":
    main()
