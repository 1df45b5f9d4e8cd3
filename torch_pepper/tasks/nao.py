"""Sec. 4.2: the NAO humanoid learns to stand on one leg (pybullet); Fig. 4.5-4.8.

Protocol: PePPER (diagonal), 20 rollouts, the 5 best, 30 iterations, 2 Gaussian time
features over 5 movement steps (26 x 2 = 52 parameters, offsets from the standing
posture), M = 0 at the start (the robot just stands: nothing scripted); the latent
dimension, initial variance and variance floor are the registry's
(``torch_pepper.tasks.TASKS["nao"].defaults``, with the reasons for each). The env, its
reward and the action-to-joint map are documented in :mod:`torch_pepper.envs.nao`.

A trial succeeds when its final mean policy lifts the left sole at least 3 cm
(``final.left_foot_height``), holds it there at least 1 s (``final.held_seconds``) and does
not fall (``final.fallen``): :func:`torch_pepper.envs.nao.succeeded`, the one rule, recorded after
every iteration as the metric ``success``.
``results.json`` also gets, per algorithm, ``"successes"``: the number of successful
trials after every iteration (from the per-iteration ``success_mean``).

Measured (``torch-pepper nao --algos pepper-adaptive,pepper --trials 10``, 2 workers on 2
shared CPU cores, ~36 s per iteration of 200 rollouts): ``pepper`` succeeds after
iterations 1, 2, 3, 4, 5, 10, 15, 20, 25, 30 in 0, 0, 1, 1, 3, 5, 6, 7, 7, **8 of 10**
(seed 0) and 0, 1, 2, 2, 3, 6, 6, 4, 8, **8** (seed 1); every success holds the sole up for
the whole 2 s hold, and in most iterations some mean policy falls (16 and 19 of 30).
Without the reward's 6 cm cap (``height_cap``) seed 0 had 4/10 at iteration 16, three mean
policies falling.

Figures (laid out by :mod:`torch_pepper.plotting.nao`): ``successes.png``, the share of
trials that succeed after each iteration per algorithm (95 % Wilson band); and, rendered by
pybullet's TinyRenderer at the end of the hold, ``final_pose.png`` (Fig. 4.5/4.6, the final mean policy
of up to 4 trials), ``first_iterations.png`` (Fig. 4.7, trial 0 after iterations 1-5),
``grid.png`` (Fig. 4.8, iterations 1, 5, 10, 15 of up to 4 trials), from the means that
:class:`PoseRecorder` keeps (``Task.on_iteration``; checkpointed, so a resumed run draws the
same figures).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from ..envs.nao import JOINT_NAMES, NUM_FEATURES, NaoOneLegEnv, NaoSimSettings, succeeded
from ..rollouts.nao import NaoRolloutPool
from ..plotting.nao import FIRST_ITERATIONS, GRID_ITERATIONS, plot_pose_figures, plot_successes, success_counts
from ..experiment import IterationHook, Task, run_task
from ..experiment.storage import atomic_write_json

__all__ = ["NaoEpisodes", "PoseRecorder", "make_task", "metrics", "run", "success_counts", "successes"]


class NaoEpisodes:
    """The task's env: ``episode(theta: (*B, H, 26, 2)) -> TensorDict [*B, H, T]``, any leading shape.

    ``workers >= 2``: a :class:`~torch_pepper.rollouts.nao.NaoRolloutPool` of that many
    processes; ``workers <= 1``: in this process (one :class:`NaoOneLegEnv` per batch
    size, cached). Both give bit-identical results.

    A worker failure is retried ``retries`` times with fresh workers (the pool restarts
    them), each retry announced by a warning line on stderr; if the last try fails too,
    the ``RuntimeError`` naming the worker propagates (and :func:`run` keeps the results so
    far in ``results.json``).

    Args:
        workers: worker processes (``<= 1``: none); with ``cluster``, Ray actors (at least 1).
        cluster: ``"ray"``, ``"auto"`` or ``"ray://HOST:PORT"``: the episodes on that Ray
            cluster's actors (:class:`~torch_pepper.rollouts.nao.NaoRayPool`), laid out
            as over ``workers`` local processes.
        retries: how many times an ``episode`` call whose worker failed is re-run.
        settings: the simulator's :class:`~torch_pepper.envs.nao.NaoSimSettings`.
    """

    def __init__(self, workers: int = 2, *, retries: int = 1, settings: NaoSimSettings | None = None,
                 cluster: str | None = None) -> None:
        self.workers = int(workers)
        self.retries = int(retries)
        self.settings = NaoSimSettings() if settings is None else settings
        self.pool = None
        if cluster is not None:
            from ..rollouts.nao import NaoRayPool

            self.pool = NaoRayPool(cluster, max(self.workers, 1), settings=self.settings)
        elif self.workers >= 2:
            self.pool = NaoRolloutPool(self.workers, settings=self.settings)
        self._envs: dict[int, NaoOneLegEnv] = {}
        self.failures: list[str] = []  # messages of the worker failures seen (recovered or not)

    def local(self, n: int) -> NaoOneLegEnv:
        """The in-process env of batch ``[n]`` (built once)."""
        if n not in self._envs:
            self._envs[n] = NaoOneLegEnv([n], settings=self.settings)
        return self._envs[n]

    def episode(self, theta: torch.Tensor) -> TensorDict:
        theta = torch.as_tensor(theta)
        batch = tuple(theta.shape[:-2])
        flat = theta.reshape(-1, *theta.shape[-2:])  # (N, 26, 2)
        if self.pool is None:
            td = self.local(flat.shape[0]).episode(flat)
        else:
            for attempt in range(self.retries + 1):
                try:
                    td = self.pool.episode(flat)
                    break
                except RuntimeError as exc:
                    self.failures.append(str(exc))
                    if attempt == self.retries:
                        raise
                    left = self.retries - attempt
                    print(f"warning: {exc}; re-running these episodes with fresh workers "
                          f"({left} {'retry' if left == 1 else 'retries'} left)", file=sys.stderr, flush=True)
        td = td.reshape(*batch, td.shape[-1])
        td.names = [None] * len(batch) + ["time"]
        return td

    def pose(self, theta: torch.Tensor, width: int = 240, height: int = 200):
        """One mean policy ``theta`` (26, 2) in this process: the image of its pose at the end
        of the hold (TinyRenderer, ``(height, width, 3)`` uint8) and its metrics as floats."""
        theta = theta.detach().to(torch.float32).cpu()
        env = self.local(1)
        m = metrics(env.episode(theta.unsqueeze(0)).unsqueeze(0), None)
        image = env.render_pose(theta=theta, width=width, height=height)
        return image, {k: v.item() for k, v in m.items()}

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        for env in self._envs.values():
            env.close()
        self._envs = {}


def metrics(td: TensorDictBase, search) -> dict[str, torch.Tensor]:
    """Per-trial metrics of the mean policy's episode ``[*B, 1, T]`` (the nao keys of ``results.json``, docs/design.md).

    ``left_foot_height`` (m, lowest point of the left sole above the ground at the end of the
    hold; at the fall for a faller), ``head_height`` (m), ``fallen`` (0/1) and
    ``held_seconds`` (the longest time the left sole stayed >= 3 cm up during the 2 s hold,
    0 after a fall) and ``success`` (0/1, :func:`~torch_pepper.envs.nao.succeeded` of the
    three), each ``(*B,)``. Their per-iteration means over trials are in ``results.json``
    (``success_mean``: the share of trials that succeed after each iteration).
    """
    nxt = td["next"]
    last = lambda key: nxt[key][..., 0, -1, 0].to(torch.float64)  # noqa: E731 - padded steps repeat the end
    out = {
        "left_foot_height": last("left_foot_height"),
        "head_height": last("head_height"),
        "fallen": nxt["fallen"][..., 0, :, 0].any(-1).to(torch.float64),
        "held_seconds": last("held_seconds"),
    }
    out["success"] = succeeded(out["left_foot_height"], out["held_seconds"], out["fallen"]).to(torch.float64)
    return out


def successes(final: dict) -> list[bool]:
    """The success of each trial from a results entry's ``final`` (:func:`~torch_pepper.envs.nao.succeeded`)."""
    ok = succeeded(torch.tensor(final["left_foot_height"], dtype=torch.float64),
                   torch.tensor(final["held_seconds"], dtype=torch.float64),
                   torch.tensor(final["fallen"], dtype=torch.float64))
    return ok.tolist()


class PoseRecorder(IterationHook):
    """``Task.on_iteration`` hook: keeps the mean policies the pose figures use.

    ``means[algo][iteration]``: ``(trials, 26, 2)`` after that iteration, for iterations
    1..5, 10, 15 and the last one. Checkpointed by the runner (:meth:`state_dict`), so a
    resumed run, also of a finished run, rebuilds the same figures.
    """

    def __init__(self, iterations: int) -> None:
        self.iterations = int(iterations)
        self.keep = set(FIRST_ITERATIONS) | set(GRID_ITERATIONS) | {self.iterations}
        self.means: dict[str, dict[int, torch.Tensor]] = {}

    def __call__(self, algo: str, iteration: int, search, td) -> None:
        if iteration in self.keep:
            self.means.setdefault(algo, {})[iteration] = search.mean.detach().cpu().clone()

    def state_dict(self) -> dict:
        return {"iterations": self.iterations, "means": self.means}

    def load_state_dict(self, state: dict) -> None:
        self.iterations, self.means = state["iterations"], state["means"]


def make_task(workers: int = 2, *, settings: NaoSimSettings | None = None, on_iteration=None,
              cluster: str | None = None) -> Task:
    """The ``nao`` task: 26 joint offsets x 2 features, rollouts over ``workers`` processes
    (Ray actors of ``cluster``, if given)."""
    return Task(name="nao", env=NaoEpisodes(workers, settings=settings, cluster=cluster), action_dim=len(JOINT_NAMES),
                feature_dim=NUM_FEATURES, metrics=metrics, on_iteration=on_iteration)


def run(cfg, out, *, progress: bool = True, resume: bool = False, logger=None, workers: int = 2,
        cluster: str | None = None) -> dict:
    """``torch-pepper nao``: results.json, successes.png, final_pose.png, first_iterations.png,
    grid.png in ``out``.

    A worker failure is retried once with fresh workers (a warning on stderr); a second
    failure stops the run with the results so far in ``results.json`` (its ``"error"``
    names the worker and what it was doing) and raises the ``RuntimeError`` (resuming then
    continues from the last checkpoint). ``resume``: continue the run checkpointed in
    ``out``. The success counts and the figures are written after the runs, every time
    (also when resuming a run that had finished), from the checkpointed :class:`PoseRecorder`.
    ``logger``: a torchrl logger for the per-iteration metrics, or None. ``cluster``: the
    episodes on that Ray cluster's actors, ``workers`` of them (see :class:`NaoEpisodes`).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recorder = PoseRecorder(cfg.iterations)
    task = make_task(workers, on_iteration=recorder, cluster=cluster)
    try:
        results = run_task(task, cfg, out, progress=progress, resume=resume, logger=logger)  # saves a broken run itself
        if task.env.failures:
            results["recovered_failures"] = list(task.env.failures)
        for entry in results["algorithms"].values():
            entry["successes"] = success_counts(entry, cfg.trials)
        atomic_write_json(out / "results.json", results)
        plot_successes([results], out / "successes.png")
        algo = "pepper" if "pepper" in recorder.means else next(iter(recorder.means), None)
        if algo is not None:
            plot_pose_figures(recorder.means[algo], out, task.env.pose, algo)
    finally:
        task.env.close()
    return results
