"""Helpers shared by test modules of several packages: synthetic batches and small policies, the
small arm's collected batches, the runs' configurations, kills at a named moment and a
held folder lock. Fixtures live in the ``conftest.py`` files."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import subprocess
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector

from torch_pepper import (
    EpisodicActor,
    PePPERPolicy,
    PoWERPolicy,
)
from torch_pepper.envs import ArmTrackingEnv, episodic_exploration
from torch_pepper.experiment import IterationHook, RunConfig, storage
from torch_pepper.experiment.storage import (
    TEMP_MARK,
    locked_folder,
)
from torch_pepper.tasks import TASKS

DT = torch.float64


def rollout_batch(policy, H=12, T=6, seed=0, reward_scale=1.0):
    """A synthetic batch [*B, H, T] drawn from the policy, with random positive rewards."""
    g = torch.Generator().manual_seed(seed)
    B = policy.batch_shape
    theta = policy.sample_theta(H, g).detach()
    phi = torch.rand(*B, H, T, policy.feature_dim, generator=g, dtype=DT) + 0.1
    a = policy(phi, theta).detach()
    r = reward_scale * torch.rand(*B, H, T, 1, generator=g, dtype=DT)
    return TensorDict(
        {
            "features": phi,
            "action": a,
            ("next", "reward"): r,
            ("next", "done"): torch.zeros(*B, H, T, 1, dtype=torch.bool),
            ("exploration", "theta"): theta.unsqueeze(-3).expand(*B, H, T, *theta.shape[-2:]),
        },
        batch_size=[*B, H, T],
    )


def pepper(noise="diagonal", B=(), d=5, p=3, n=2, seed=0):
    return PePPERPolicy(
        action_dim=d, feature_dim=p, latent_dim=n, noise=noise, init_variance=0.3,
        batch_shape=B, generator=torch.Generator().manual_seed(seed), dtype=DT,
    )


def power(cov, B=(), d=5, p=3):
    return PoWERPolicy(action_dim=d, feature_dim=p, covariance=cov, init_variance=0.3, batch_shape=B, dtype=DT)


def grads_at_em_result(policy, loss, td):
    loss.em_step(td)
    policy.zero_grad()
    loss(td)["loss_em"].backward()
    return {name: (p.grad, p.detach()) for name, p in policy.named_parameters()}


def small_arm(batch=(2, 3)):
    return ArmTrackingEnv(num_joints=3, horizon=5, num_features=3, batch_size=batch)


def small_policy(dtype=None):
    return PePPERPolicy(action_dim=3, feature_dim=3, latent_dim=2, init_variance=0.05, batch_shape=(2,),
                        generator=torch.Generator().manual_seed(0), dtype=dtype)


def collect(pol, frames, batches=1, dtype=None, **kwargs):
    env = episodic_exploration(small_arm(), pol)
    collector = Collector(env, EpisodicActor(pol, seed=1), frames_per_batch=frames, total_frames=frames * batches,
                          **kwargs)
    out = [td for td in collector]
    collector.shutdown()
    return out


KILLED = 137


def killed_while_publishing(name: str, n: int, fn) -> None:
    """Run ``fn()`` in a forked child that exits at once (``os._exit``: no ``except``, no
    ``finally``, like ``kill -9``) when it is about to publish ``name`` for the ``n``-th time,
    the file written to its temporary name."""

    def child() -> None:
        import torch

        # an OpenMP thread pool of the parent does not survive the fork: a parallel op would
        # wait for its threads for good; one thread runs every op inline
        torch.set_num_threads(1)
        calls, publish = [0], storage._publish

        def dying_publish(tmp, path):
            if Path(path).name == name:
                calls[0] += 1
                if calls[0] == n:
                    os._exit(KILLED)
            publish(tmp, path)

        storage._publish = dying_publish
        try:
            fn()
        finally:
            os._exit(0 if calls[0] < n else 1)

    proc = multiprocessing.get_context("fork").Process(target=child)
    proc.start()
    proc.join()
    assert proc.exitcode == KILLED, f"the run ended before its {n}-th {name}: make it longer"


def signal_at_checkpoint(proc: subprocess.Popen, ckpt: Path, algo: str, iteration: int, signum: int) -> None:
    """Send ``signum`` to the command ``proc`` once its checkpoint ``ckpt`` holds ``algo`` at
    ``iteration`` or later (its next iteration under way), and wait for it to end."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            state = torch.load(ckpt, weights_only=False)
        except (FileNotFoundError, EOFError, RuntimeError):
            state = None
        cur = state and state.get("current", state)
        if cur and cur["algo"] == algo and cur["iteration"] >= iteration:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before the signal: make it longer"
    proc.send_signal(signum)
    proc.wait(timeout=60)


def _hold(folder: Path, held, release) -> None:
    with locked_folder(folder):
        held.set()
        release.wait()


@contextlib.contextmanager
def another_run_holds(folder: Path):
    """A live process holds ``folder``'s lock while the block runs; yields its pid."""
    ctx = multiprocessing.get_context("fork")
    held, release = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_hold, args=(folder, held, release))
    proc.start()
    try:
        assert held.wait(30), "the other process did not take the lock"
        yield proc.pid
    finally:
        release.set()
        proc.join()


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if TEMP_MARK in p.name)


def small_config(**kw) -> RunConfig:
    return RunConfig(**dict(dict(algos=["pepper", "power-full"], trials=2, iterations=4, rollouts=6, elites=3,
                                 latent_dim=2, init_variance=0.01, checkpoint_every=0.0), **kw))


def strip_seconds(results):
    results = json.loads(json.dumps(results))
    for entry in results["algorithms"].values():
        entry.pop("seconds")
    return results


def config():
    return RunConfig(algos=["pepper", "cmaes", "power-full"], trials=3, iterations=10, rollouts=8,
                     elites=4, latent_dim=2, init_variance=0.01, checkpoint_every=0.0)


class Interrupt(IterationHook):
    def __init__(self, algo, at):
        self.algo, self.at = algo, at

    def __call__(self, algo, iteration, search, td):
        if algo == self.algo and iteration == self.at:
            raise KeyboardInterrupt


QUIET = dict(progress=False, logger=None)


DEFAULTS = TASKS["nao"].defaults
