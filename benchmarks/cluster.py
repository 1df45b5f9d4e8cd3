"""Time one iteration's rollouts on Ray actors against the local pool's processes, on NAO and
on HalfCheetah: 1 and 2 Ray actors against 1 and 2 local workers, on one local Ray cluster of
two nodes with one CPU each (``ray.cluster_utils.Cluster``), all in one run.

    python benchmarks/cluster.py [--tasks nao,halfcheetah] [--rollouts 20] [--trials 2] [--repeats 5] [--rounds 3]

- ``nao``: one ``episode`` call of ``NaoRolloutPool`` (local) and ``NaoRayPool`` (Ray) on
  ``rollouts`` draws ``theta ~ N(0, 0.01)``, ``(26, 2)`` each.
- ``halfcheetah``: one rollout call of ``train``'s episodes (``EnvEpisodes`` with a
  ``PlayerPool`` or a ``RayPlayerPool`` of players of ``HalfCheetah-v5`` with observation
  features): ``trials x rollouts`` episodes of 1000 steps (a run of ``--trials`` learners),
  ``Theta ~ N(0, 0.01)``, ``(6, 18)`` each; worker ``k`` of ``W`` plays its block of
  ``trials x rollouts / W`` rows. Needs the ``[gym]`` extra.

Start-up (processes, actors, simulators) is excluded: every configuration plays one call
first. The four configurations run one after another, in ``--rounds`` rounds (this shared
host's speed drifts by up to 2x over minutes; the rounds spread every configuration over the
drift). Every time is the best over the rounds of ``--repeats`` calls on the same draws for
every configuration; the results are checked bit-identical between the local pool and Ray with
the same number of workers. Ratios are between best times, measured in the same process.
The goals: Ray with 2 actors at least 1.7x Ray with 1, and within 1.15x of the local pool
with 2 workers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# run as a script, this file's folder is sys.path[0], and the gym benchmark beside it would be
# the "gym" module that torchrl's Gym wrapper imports (to tell gym from gymnasium)
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import torch  # noqa: E402


def timed(call, draws: list[torch.Tensor]) -> tuple[float, float, list]:
    """(best, median seconds, results) of ``call`` over ``draws`` (after one warm call)."""
    call(draws[0])
    seconds, results = [], []
    for theta in draws:
        t0 = time.perf_counter()
        results.append(call(theta))
        seconds.append(time.perf_counter() - t0)
    return min(seconds), statistics.median(seconds), results


def nao(rollouts: int, repeats: int, trials: int):
    """The draws and ``make(kind, workers) -> (call, close)`` of the NAO episodes."""
    from torch_pepper.rollouts.nao import NaoRolloutPool
    from torch_pepper.rollouts.nao import NaoRayPool

    g = torch.Generator().manual_seed(0)
    draws = [0.1 * torch.randn(rollouts, 26, 2, generator=g) for _ in range(repeats)]

    def make(kind: str, workers: int):
        pool = NaoRolloutPool(workers) if kind == "local" else NaoRayPool("auto", workers)
        return pool.episode, pool.close

    return draws, make


def halfcheetah(rollouts: int, repeats: int, trials: int):
    """The draws and ``make(kind, workers) -> (call, close)`` of HalfCheetah's rollouts as ``train`` plays them."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from torch_pepper.envs import GymFactory
    from torch_pepper.envs.feature_transforms import with_features
    from torch_pepper.pools.players import PlayerPool
    from torch_pepper.pools.ray_players import RayPlayerPool
    from torch_pepper.rollouts.env_episodes import EnvEpisodes
    from torch_pepper.rollouts.setup import FeaturedEnvPlayers

    T, transform = 1000, dict(max_steps=None, num_features=None, observation_keys=None)
    players = FeaturedEnvPlayers(GymFactory("HalfCheetah-v5"), "observation", transform, T)
    g = torch.Generator().manual_seed(0)
    draws = [0.1 * torch.randn(trials, rollouts, 6, 18, generator=g, dtype=torch.float64) for _ in range(repeats)]

    def make(kind: str, workers: int):
        pool = PlayerPool(workers, players) if kind == "local" else RayPlayerPool("auto", workers, players)
        evaluation = with_features(GymFactory("HalfCheetah-v5")(num_envs=trials), "observation", **transform)
        episodes = EnvEpisodes(None, evaluation, max_steps=T, groups=trials, seed=0, pool=pool)

        def call(theta):
            episodes.restart()  # every call from the same statistics and seeds
            return episodes.episode(theta)

        def close():
            pool.close()
            evaluation.close()

        return call, close

    return draws, make


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="nao,halfcheetah")
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--trials", type=int, default=2, help="HalfCheetah's learners (NAO: one)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)

    import ray
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    nodes.add_node(num_cpus=1)
    ray.init(address=nodes.address, include_dashboard=False, log_to_driver=False)
    print(f"{args.rollouts} rollouts per iteration, {os.cpu_count()} CPU cores, best of {args.rounds} rounds of "
          f"{args.repeats}")
    try:
        for task in args.tasks.split(","):
            draws, make = {"nao": nao, "halfcheetah": halfcheetah}[task](args.rollouts, args.repeats, args.trials)
            times, results = {}, {}
            for round_ in range(args.rounds):
                for workers in (1, 2):
                    for kind in ("local", "ray"):
                        call, close = make(kind, workers)
                        try:
                            best, median, out = timed(call, draws)
                        finally:
                            close()
                        times[kind, workers] = min(best, times.get((kind, workers), best))
                        results[kind, workers] = out
                        print(f"{task} round {round_ + 1} {kind:5s} {workers} worker{'s' * (workers > 1)}: best "
                              f"{best:.2f} s, median {median:.2f} s per iteration")
            for workers in (1, 2):
                same = all(torch.equal(a["next", "reward"], b["next", "reward"])
                           for a, b in zip(results["local", workers], results["ray", workers]))
                print(f"  local and Ray with {workers}: {'bit-identical' if same else 'DIFFERENT'} rewards")
            print(f"{task}: best of the rounds: " + ", ".join(f"{k} {w}: {t:.2f} s" for (k, w), t in times.items()))
            print(f"{task}: Ray 2 actors vs 1: {times['ray', 1] / times['ray', 2]:.2f}x faster (goal >= 1.7x); "
                  f"Ray 2 actors vs the local pool of 2: {times['ray', 2] / times['local', 2]:.2f}x its time "
                  f"(goal <= 1.15x); local 2 workers vs 1: {times['local', 1] / times['local', 2]:.2f}x faster")
    finally:
        ray.shutdown()
        nodes.shutdown()


if __name__ == "__main__":
    main()
