"""Time one NAO iteration (20 rollouts) on Ray actors against the local pool's processes:
1 and 2 Ray actors (``NaoRayPool``) and 1 and 2 local workers (``NaoRolloutPool``), on one
local Ray cluster of two nodes with one CPU each (``ray.cluster_utils.Cluster``), all in
one run.

    python benchmarks/cluster.py [--rollouts 20] [--repeats 5] [--init-variance 0.01]

Each "iteration" is one ``episode`` call on ``rollouts`` parameter draws ``theta ~ N(0, s0)``.
Start-up (processes, actors, simulators) is excluded: every configuration plays one call
first. Every time is the best of ``--repeats`` calls on the same draws for every
configuration; the results are checked bit-identical between the local pool and Ray with
the same number of workers. Ratios are between best times, measured in the same process.
The goals: Ray with 2 actors at least 1.7x Ray with 1, and within 1.15x of the local pool
with 2 workers.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def timed(pool, draws: list[torch.Tensor]) -> tuple[float, float, list]:
    """(best, median seconds, results) of ``pool.episode`` over ``draws`` (after one warm call)."""
    pool.episode(draws[0])
    seconds, results = [], []
    for theta in draws:
        t0 = time.perf_counter()
        results.append(pool.episode(theta))
        seconds.append(time.perf_counter() - t0)
    return min(seconds), statistics.median(seconds), results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--init-variance", type=float, default=0.01)
    args = parser.parse_args()
    torch.set_num_threads(1)

    import ray
    from ray.cluster_utils import Cluster

    from torch_pepper.envs.nao import NaoRolloutPool
    from torch_pepper.envs.nao.ray_pool import NaoRayPool

    g = torch.Generator().manual_seed(0)
    draws = [args.init_variance ** 0.5 * torch.randn(args.rollouts, 26, 2, generator=g) for _ in range(args.repeats)]
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    nodes.add_node(num_cpus=1)
    ray.init(address=nodes.address, include_dashboard=False, log_to_driver=False)
    times, results = {}, {}
    try:
        for workers in (1, 2):
            for name, make in (("local", lambda w: NaoRolloutPool(w)), ("ray", lambda w: NaoRayPool("auto", w))):
                pool = make(workers)
                try:
                    best, median, out = timed(pool, draws)
                finally:
                    pool.close()
                times[name, workers], results[name, workers] = best, out
                print(f"{name:5s} {workers} worker{'s' * (workers > 1)}: best {best:.2f} s, median {median:.2f} s "
                      f"per iteration of {args.rollouts} rollouts")
            same = all(torch.equal(a["next", "reward"], b["next", "reward"])
                       for a, b in zip(results["local", workers], results["ray", workers]))
            print(f"  local and Ray with {workers}: {'bit-identical' if same else 'DIFFERENT'} rewards")
    finally:
        ray.shutdown()
        nodes.shutdown()
    print(f"Ray 2 actors vs 1: {times['ray', 1] / times['ray', 2]:.2f}x faster (goal >= 1.7x)")
    print(f"Ray 2 actors vs the local pool of 2: {times['ray', 2] / times['local', 2]:.2f}x its time (goal <= 1.15x)")
    print(f"local 2 workers vs 1: {times['local', 1] / times['local', 2]:.2f}x faster")


if __name__ == "__main__":
    main()
