"""Time one NAO iteration (20 rollouts) in-process and with 1 and 2 worker processes, against
the physics-only time of the same rollouts.

    python benchmarks/nao.py [--rollouts 20] [--repeats 5] [--init-variance 0.01] [--solver-iterations 50]

Each "iteration" is one ``episode`` call on ``rollouts`` parameter draws
``theta ~ N(0, s0)`` (s0 in rad^2 per entry), the cost of one PePPER iteration's sampling
(the EM update itself is negligible). Worker start-up is excluded (done once per run).
The same draws are used for every configuration, and the results are checked to be
bit-identical. The workers are :class:`~torch_pepper.envs.nao.NaoRolloutPool`'s own
processes, each running whole episodes. Every time is the best of ``--repeats`` calls
(each call on its own draw): on a shared host the other calls measure the neighbours, so
the ratios are taken between best times; the median is printed beside it.

Physics-only time: pybullet's ``stepSimulation`` is wrapped with a timer in this process,
so the in-process runs report the seconds spent inside the physics engine. Each episode is
also run alone in this process, and the pool's queue (each worker takes the next episode
when it is free) is replayed on those physics times: the busier worker's total is the floor
of a 2-worker iteration on an ideal machine (printed beside a fixed deal of the episodes,
``i`` on worker ``i % 2``, and a perfect split). Two processes do not run at twice the speed of one
on every host (shared cores, frequency limits), so the host's own speed-up of two
CPU-bound Python processes over one is measured first and printed beside it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time

import torch

from torch_pepper.envs.nao import NaoOneLegEnv, NaoSimSettings, import_pybullet
from torch_pepper.rollouts.nao import NaoRolloutPool


def _spin(n: int) -> float:
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    return time.perf_counter() - t0


def host_speedup(n: int = 6_000_000) -> float:
    """How much more CPU-bound work two processes finish per second than one, on this host."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_spin, [1000, 1000])  # start both
        alone = min(pool.apply(_spin, (n,)) for _ in range(2))
        together = max(pool.map(_spin, [n, n]))
    return 2 * alone / together


def queue_floor(costs: list[float], workers: int) -> float:
    """The physics time of a call whose episodes (physics ``costs`` each, in order) go to
    whichever of ``workers`` is free first, as :class:`NaoRolloutPool`'s queue hands them."""
    free = [0.0] * workers
    for c in costs:
        free[free.index(min(free))] += c
    return max(free)


class PhysicsClock:
    """Wraps ``pybullet.stepSimulation`` in this process and sums the seconds spent in it."""

    def __init__(self) -> None:
        self.p = import_pybullet()
        self.step = self.p.stepSimulation
        self.seconds = 0.0

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return self.step(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0

        self.p.stepSimulation = timed

    def measure(self, fn, *args):
        """``(wall seconds, physics seconds, result)`` of ``fn(*args)``."""
        before, t0 = self.seconds, time.perf_counter()
        out = fn(*args)
        return time.perf_counter() - t0, self.seconds - before, out

    def close(self) -> None:
        self.p.stepSimulation = self.step


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--init-variance", type=float, default=0.01)
    ap.add_argument("--solver-iterations", type=int, default=NaoSimSettings().solver_iterations,
                    help="pybullet's numSolverIterations (the task's default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    settings = NaoSimSettings(solver_iterations=args.solver_iterations)
    print(f"{args.rollouts} rollouts per iteration, {os.cpu_count()} CPU cores, "
          f"{settings.solver_iterations} solver iterations")
    print(f"host: 2 CPU-bound processes run {host_speedup():.2f}x as fast as 1")
    g = torch.Generator().manual_seed(args.seed)
    thetas = [torch.randn(args.rollouts, 26, 2, generator=g) * args.init_variance**0.5
              for _ in range(args.repeats)]

    clock = PhysicsClock()
    env = NaoOneLegEnv([args.rollouts], settings=settings)
    runs = [clock.measure(env.episode, th) for th in thetas]
    ref = runs[-1][2]
    best = min(runs, key=lambda r: r[0])
    t_in, phys = best[0], best[1]
    fallen = ref["next", "fallen"].any(-2).float().mean().item()
    print(f"in-process : {t_in:6.2f} s/iteration, {phys:.2f} s of it physics ({phys / t_in:.0%}; median "
          f"{statistics.median(r[0] for r in runs):.2f} s; {fallen:.0%} of the last draw fell)")
    env.close()
    # each episode alone (a one-robot env, as in a worker): the physics a worker pays for it
    single = NaoOneLegEnv([1], settings=settings)
    costs = [[clock.measure(single.episode, th[i:i + 1])[1] for i in range(args.rollouts)] for th in thetas]
    single.close()

    best_of = {}
    for workers in (1, 2):
        with NaoRolloutPool(workers=workers, settings=settings) as pool:
            t0 = time.perf_counter()
            pool.start()
            t_start = time.perf_counter() - t0
            calls = [clock.measure(pool.episode, th) for th in thetas]  # the physics runs in the workers
            times, out = [c[0] for c in calls], calls[-1][2]
            same = all(torch.equal(ref[k], out[k]) for k in ref.keys(True, True))
            t0 = time.perf_counter()
            pool.episode(thetas[-1][:1])  # one mean policy
            t_mean = time.perf_counter() - t0
        best_of[workers] = min(range(len(times)), key=times.__getitem__), min(times)
        print(f"{workers} worker(s): {min(times):6.2f} s/iteration  (median {statistics.median(times):.2f} s; "
              f"start-up {t_start:.1f} s; one mean-policy episode {t_mean:.2f} s; "
              f"bit-identical to in-process: {same})")
    j, t2 = best_of[2]
    c = costs[j]
    queue, deal, split = queue_floor(c, 2), max(sum(c[0::2]), sum(c[1::2])), sum(c) / 2
    print(f"physics floor of a 2-worker iteration (the draw of the fastest 2-worker call): {queue:.2f} s "
          f"with the pool's queue (a fixed deal, episode i on worker i % 2: {deal:.2f} s; a perfect split: "
          f"{split:.2f} s)")
    print(f"speed-up of 2 workers over 1: {best_of[1][1] / t2:.2f}x; 2 workers take "
          f"{t2 / queue:.2f}x the physics floor {queue:.2f} s and {t2 / phys:.2f}x the "
          f"in-process physics time {phys:.2f} s")
    clock.close()


if __name__ == "__main__":
    main()
