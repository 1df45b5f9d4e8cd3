"""Steps per second of ``torch_pepper.train``'s rollouts on a Gymnasium env, against a plain
Gymnasium vector-env loop with the same linear policy, torchrl's ``Collector``, and MuJoCo's
own stepping (the floor: physics alone).

    python benchmarks/gym.py [--env HalfCheetah-v5] [--rollouts 50] [--steps 1000] [--repeats 3]

Every path plays the same ``rollouts`` parameter matrices ``Theta`` (``(d, o + 1)``, drawn once)
with observation features ``[(s - loc) / scale, 1]`` and actions clipped to the env's bounds,
for ``steps`` steps (HalfCheetah never ends early):

- ``plain``: ``gymnasium.make_vec(..., vectorization_mode="sync")`` and a numpy loop.
- ``train``: one :class:`torch_pepper.rollouts.env_episodes.EnvEpisodes` call, the whole of ``train``'s
  per-iteration sampling: torchrl's ``GymWrapper`` and transforms reset the copies, and the
  steps go to Gymnasium's vector env directly (:mod:`torch_pepper.rollouts.gym_steps`).
- ``train, torchrl steps``: the same call with every step through torchrl's ``GymWrapper``
  and transforms (``step_and_maybe_reset``), the loop the direct steps replace.
- ``train iteration``: a whole ``train`` iteration (sampling, the EM update, and the
  evaluation of the mean policy on one more episode, stepped alone), from a 5-iteration
  ``train`` run, per iteration (its initial evaluation included).
- ``collector``: torchrl's ``Collector`` (``reset_at_each_iter``) with an actor computing the
  same actions, one batch of ``rollouts x steps`` frames.
- ``mujoco``: ``mujoco.mj_step`` on the copies' models and data, ``frame_skip`` steps each,
  no Python env around it: the arithmetic floor of any loop.

Reported: median seconds and steps/s of each, and each one's ratio to ``plain``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# run as a script, this file's folder is sys.path[0], and this file would be the "gym" module
# that torchrl's Gym wrapper imports (to tell gym from gymnasium)
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np
import torch

from torch_pepper.envs.gym import mujoco_warnings_as_python_warnings


def plain_loop(env_id: str, theta: np.ndarray, loc, scale, steps: int, seed: int) -> float:
    import gymnasium as gym

    n = theta.shape[0]
    with mujoco_warnings_as_python_warnings():  # as GymFactory builds its copies
        env = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync",
                           vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    low, high = env.single_action_space.low, env.single_action_space.high
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    total = np.zeros(n)
    for _ in range(steps):
        phi = np.concatenate([(obs - loc) / scale, np.ones((n, 1))], -1)
        a = np.clip(np.einsum("ndp,np->nd", theta, phi), low, high)
        obs, r, term, trunc, _ = env.step(a.astype(np.float32))
        total += r
    elapsed = time.perf_counter() - t0
    env.close()
    return elapsed


def train_sampling(env_id: str, theta: torch.Tensor, loc, scale, steps: int, seed: int, direct: bool = True) -> float:
    from torch_pepper.envs import GymFactory
    from torch_pepper.envs.feature_transforms import with_features
    from torch_pepper.rollouts.env_episodes import EnvEpisodes

    n = theta.shape[0]
    env = with_features(GymFactory(env_id)(num_envs=n), "observation")
    episodes = EnvEpisodes(env, env, max_steps=steps, groups=1, seed=seed)
    if not direct:
        episodes.players["rollout"].direct = None
    with torch.no_grad():
        episodes.moments.mean.copy_(torch.as_tensor(loc))
        episodes.moments.m2.copy_(torch.as_tensor(scale) ** 2)
        episodes.moments.count.fill_(1.0)
    t0 = time.perf_counter()
    episodes.episode(theta.unsqueeze(0))
    elapsed = time.perf_counter() - t0
    env.close()
    return elapsed


def train_iteration(env_id: str, rollouts: int, steps: int, seed: int) -> float:
    from torch_pepper import train
    from torch_pepper.envs import GymFactory

    res = train(GymFactory(env_id), "pepper", "observation", iterations=5, rollouts=rollouts, max_steps=steps,
                seed=seed, progress=False)
    return res["algorithms"]["pepper"]["seconds"] / 5


def collector(env_id: str, theta: torch.Tensor, loc, scale, steps: int, seed: int) -> float:
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import Collector

    from torch_pepper.envs import GymFactory
    from torch_pepper.envs.feature_transforms import ObservationFeatures, find_transform, with_features

    n = theta.shape[0]
    env = with_features(GymFactory(env_id)(num_envs=n), "observation", max_steps=steps)
    env.observation_spec
    find_transform(env, ObservationFeatures).set_statistics(torch.as_tensor(loc), torch.as_tensor(scale))
    spec = env.action_spec
    def act(phi):
        return spec.project((theta @ phi.to(theta.dtype).unsqueeze(-1)).squeeze(-1).to(spec.dtype))

    actor = TensorDictModule(act, in_keys=["features"], out_keys=["action"])
    env.set_seed(seed)
    c = Collector(env, actor, frames_per_batch=n * steps, total_frames=n * steps, reset_at_each_iter=True)
    t0 = time.perf_counter()
    next(iter(c))
    elapsed = time.perf_counter() - t0
    c.shutdown()
    return elapsed


def mujoco_floor(env_id: str, n: int, steps: int, seed: int) -> float:
    import gymnasium as gym
    import mujoco

    with mujoco_warnings_as_python_warnings():
        envs = [gym.make(env_id).unwrapped for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    models = [(e.model, e.data, e.frame_skip) for e in envs]
    t0 = time.perf_counter()
    for _ in range(steps):
        for model, data, skip in models:
            mujoco.mj_step(model, data, nstep=skip)
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="HalfCheetah-v5")
    ap.add_argument("--rollouts", type=int, default=50)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # one thread: these are small ops, stepped one at a time
    import gymnasium as gym

    with mujoco_warnings_as_python_warnings():
        probe = gym.make(args.env)
    o, d = probe.observation_space.shape[0], probe.action_space.shape[0]
    probe.close()
    g = torch.Generator().manual_seed(args.seed)
    theta = torch.randn(args.rollouts, d, o + 1, generator=g, dtype=torch.float64) * 0.05
    loc, scale = np.zeros(o), np.ones(o)
    frames = args.rollouts * args.steps
    print(f"{args.env}: {args.rollouts} rollouts x {args.steps} steps = {frames} steps per iteration, "
          f"d = {d}, p = {o + 1}; {os.cpu_count()} CPU cores, 1 torch thread")
    runs = {
        "plain": lambda: plain_loop(args.env, theta.numpy(), loc, scale, args.steps, args.seed),
        "train": lambda: train_sampling(args.env, theta, loc, scale, args.steps, args.seed),
        "train, torchrl steps": lambda: train_sampling(args.env, theta, loc, scale, args.steps, args.seed, False),
        "collector": lambda: collector(args.env, theta, loc, scale, args.steps, args.seed),
        "mujoco": lambda: mujoco_floor(args.env, args.rollouts, args.steps, args.seed),
    }
    times = {}
    for _ in range(args.repeats):  # interleaved, so that a busy moment hits every path alike
        for name, fn in runs.items():
            times.setdefault(name, []).append(fn())
    times["train iteration"] = [train_iteration(args.env, args.rollouts, args.steps, args.seed)]
    base = statistics.median(times["plain"])
    for name in ("mujoco", "plain", "train", "train, torchrl steps", "train iteration", "collector"):
        t = statistics.median(times[name])
        print(f"{name:>20}: {t:7.2f} s  {frames / t:9.0f} steps/s  {t / base:5.2f}x plain   "
              f"(runs {', '.join(f'{x:.2f}' for x in times[name])})")


if __name__ == "__main__":
    main()
