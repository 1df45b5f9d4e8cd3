"""Sec. 4.2: the NAO humanoid learns to stand on one leg (pybullet); Fig. 4.5-4.8.

Protocol (DESIGN, issue 4): PePPER (diagonal), 20 rollouts, the 5 best, 30 iterations, 2
Gaussian time features over 5 movement steps (26 x 2 = 52 parameters, offsets from the
standing posture), M = 0 at the start (the robot just stands: nothing scripted), then
:data:`LATENT_DIM`, :data:`INIT_VARIANCE` and :data:`VARIANCE_FLOOR` below. The env, its
reward and the action-to-joint map are documented in :mod:`torch_pepper.envs.nao`.

A trial succeeds when its final mean policy lifts the left sole at least 3 cm
(``final.left_foot_height``), holds it there at least 1 s (``final.held_seconds``) and does
not fall (``final.fallen``): :func:`successes`. ``results.json`` also gets, per algorithm,
``"successes"``: the number of successful trials after iterations 1..5, 10, 15 and the last.

Measured (``torch-pepper nao --trials 10``, seed 0, 2 workers on the shared 2-core
machine, 1302 s, ~4.1 s per 20 rollouts): successes after iterations 1, 2, 3, 4, 5, 10,
15, 30: 0, 0, 1, 1, 3, 5, 6, **8 of 10**; the 8 hold the sole 5.4-9.1 cm up for the whole
2 s hold (mean 7.3 cm); of the two others one mean policy falls, one does not lift. Without
the reward's 6 cm cap (``height_cap``, :mod:`torch_pepper.envs.nao`) the same run had 4/10
at iteration 16, three mean policies falling. The 5-iteration stretch goal (8/10) is not
met: 3/10.

Figures (pybullet TinyRenderer, the pose at the end of the hold): ``final_pose.png``
(Fig. 4.5/4.6, the final mean policy of up to 4 trials), ``first_iterations.png``
(Fig. 4.7, trial 0 after iterations 1-5), ``grid.png`` (Fig. 4.8, iterations 1, 5, 10,
15 of up to 4 trials), from the means that :class:`PoseRecorder` keeps
(``Task.on_iteration``; checkpointed, so a resumed run draws the same figures).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from ..envs.nao import JOINT_NAMES, LIFT_HEIGHT, NUM_FEATURES, NaoOneLegEnv, NaoRolloutPool, save_pose_grid
from ..runner import Task, run_task
from ..storage import atomic_save, atomic_write_json

__all__ = [
    "LATENT_DIM",
    "INIT_VARIANCE",
    "VARIANCE_FLOOR",
    "NaoEpisodes",
    "PoseRecorder",
    "make_task",
    "metrics",
    "run",
    "success_counts",
    "successes",
]

LATENT_DIM = 5
"""n = 5 latent dims of the 26-dim action space. A lift needs a few coordinated groups
(the weight shift: both hip rolls with both ankle rolls; the left leg's hip, knee and
ankle pitch; the arms and head for balance), so a handful of directions; with 20 rollouts
and 5 elites per update, n must stay well below the 25 samples that estimate W."""

INIT_VARIANCE = 0.01
"""s0 = 0.01 rad^2 per parameter (0.1 rad = 5.7 deg standard deviation), half in W, half in
D (the policy's fixed split). Measured on 4 trials (seed 0, before the reward's 6 cm cap),
fraction of the first iteration's 20 rollouts that fell and successes after 5 iterations:
s0 = 0.01: 38 %, 0/4 (2/4 at iteration 7); 0.03: 85 %, 1/4; and with reward variants
(``top_weight`` 0.5, partly head weight 0.25 and a 0.003 floor) 0.02: 70 %, 1/4;
0.015: 61 %, 0/4 (2/4 at iteration 4, 0/4 at 7: mean policies falling) -- a larger s0
sometimes lifts sooner but leaves few non-falling rollouts to learn from and a mean
policy on the edge of balance (mean policies that fell: up to 2/4). The scripted lift
needs offsets of 0.25-0.7 rad, a few standard deviations of s0 = 0.01."""

VARIANCE_FLOOR = 1e-6
"""rad^2: a numerical floor only. EM did not collapse the exploration here (the mean
variance per parameter settles at ~0.006 rad^2 after a few iterations with s0 = 0.01),
so a floor that binds was not needed."""

#: Fig. 4.8's iterations.
GRID_ITERATIONS = (1, 5, 10, 15)
#: Fig. 4.7: the poses after the first five iterations.
FIRST_ITERATIONS = (1, 2, 3, 4, 5)
#: How many trials the pose figures show.
FIGURE_TRIALS = 4


class NaoEpisodes:
    """The task's env: ``episode(theta: (*B, H, 26, 2)) -> TensorDict [*B, H, T]``, any leading shape.

    ``workers >= 2``: a :class:`~torch_pepper.envs.nao.NaoRolloutPool` of that many
    processes; ``workers <= 1``: in this process (one :class:`NaoOneLegEnv` per batch
    size, cached). Both give bit-identical results.

    A worker that dies is retried once with fresh workers (the pool restarts them); if
    the retry fails too, the ``RuntimeError`` naming the worker propagates (and
    :func:`run` saves the results so far before re-raising).

    Args:
        workers: worker processes (``<= 1``: none).
        retries: how many times an iteration whose worker died is re-run.
        **sim_kwargs: forwarded to every :class:`NaoOneLegEnv` (reward shape, timing).
    """

    def __init__(self, workers: int = 2, *, retries: int = 1, **sim_kwargs) -> None:
        self.workers = int(workers)
        self.retries = int(retries)
        self.sim_kwargs = dict(sim_kwargs)
        self.pool = NaoRolloutPool(self.workers, **self.sim_kwargs) if self.workers >= 2 else None
        self._envs: dict[int, NaoOneLegEnv] = {}
        self.failures: list[str] = []  # messages of the worker deaths seen (recovered or not)

    def _local(self, n: int) -> NaoOneLegEnv:
        if n not in self._envs:
            self._envs[n] = NaoOneLegEnv([n], **self.sim_kwargs)
        return self._envs[n]

    def episode(self, theta: torch.Tensor) -> TensorDict:
        theta = torch.as_tensor(theta)
        batch = tuple(theta.shape[:-2])
        flat = theta.reshape(-1, *theta.shape[-2:])  # (N, 26, 2)
        if self.pool is None:
            td = self._local(flat.shape[0]).episode(flat)
        else:
            for attempt in range(self.retries + 1):
                try:
                    td = self.pool.episode(flat)
                    break
                except RuntimeError as exc:
                    self.failures.append(str(exc))
                    if attempt == self.retries:
                        raise
        td = td.reshape(*batch, td.shape[-1])
        td.names = [None] * len(batch) + ["time"]
        return td

    def render(self, theta: torch.Tensor, width: int = 240, height: int = 200):
        """Image of the pose at the end of the hold of ``theta``'s (26, 2) episode (TinyRenderer)."""
        return self._local(1).render_pose(theta=theta.detach().to(torch.float32).cpu(), width=width,
                                          height=height)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        for env in self._envs.values():
            env.close()
        self._envs = {}


def metrics(td: TensorDictBase, search) -> dict[str, torch.Tensor]:
    """Per-trial metrics of the mean policy's episode ``[*B, 1, T]`` (DESIGN's nao keys).

    ``left_foot_height`` (m, lowest point of the left sole above the ground at the end of the
    hold; at the fall for a faller), ``head_height`` (m), ``fallen`` (0/1) and
    ``held_seconds`` (the longest time the left sole stayed >= 3 cm up during the 2 s hold,
    0 after a fall), each ``(*B,)``.
    """
    nxt = td["next"]
    last = lambda key: nxt[key][..., 0, -1, 0].to(torch.float64)  # noqa: E731 - padded steps repeat the end
    return {
        "left_foot_height": last("left_foot_height"),
        "head_height": last("head_height"),
        "fallen": nxt["fallen"][..., 0, :, 0].any(-1).to(torch.float64),
        "held_seconds": last("held_seconds"),
    }


def successes(final: dict, *, height: float = LIFT_HEIGHT, seconds: float = 1.0) -> list[bool]:
    """Issue 4's success per trial from a results entry's ``final``: sole >= 3 cm, >= 1 s, no fall."""
    return [
        h >= height and s >= seconds and not f
        for h, s, f in zip(final["left_foot_height"], final["held_seconds"], final["fallen"])
    ]


class PoseRecorder:
    """``Task.on_iteration`` hook: keeps the mean policies the figures show.

    ``means[algo][iteration]``: ``(trials, 26, 2)`` after that iteration, for iterations
    1..5, 10, 15 and the last one.
    """

    def __init__(self, iterations: int) -> None:
        self.iterations = int(iterations)
        self.keep = set(FIRST_ITERATIONS) | set(GRID_ITERATIONS) | {self.iterations}
        self.means: dict[str, dict[int, torch.Tensor]] = {}

    def __call__(self, algo: str, iteration: int, search, td) -> None:
        if iteration in self.keep:
            self.means.setdefault(algo, {})[iteration] = search.mean.detach().cpu().clone()

    def state_dict(self) -> dict:  # checkpointed by the runner, so a resumed run draws the same figures
        return {"iterations": self.iterations, "means": self.means}

    def load_state_dict(self, state: dict) -> None:
        self.iterations, self.means = state["iterations"], state["means"]


def make_task(workers: int = 2, *, on_iteration=None, **sim_kwargs) -> Task:
    """The ``nao`` task: 26 joint offsets x 2 features, rollouts over ``workers`` processes."""
    return Task(name="nao", env=NaoEpisodes(workers, **sim_kwargs), action_dim=len(JOINT_NAMES),
                feature_dim=NUM_FEATURES, metrics=metrics, on_iteration=on_iteration)


def success_counts(task: Task, recorder: PoseRecorder, algo: str) -> dict[str, int]:
    """How many trials' mean policies succeed after each recorded iteration (1..5, 10, 15, last)."""
    means = recorder.means.get(algo, {})
    if not means:
        return {}
    its = sorted(means)
    theta = torch.stack([means[i] for i in its])  # (iterations, trials, 26, 2)
    m = metrics(task.env.episode(theta.unsqueeze(-3)).flatten(0, 1), None)  # [its * trials]
    ok = (m["left_foot_height"] >= LIFT_HEIGHT) & (m["held_seconds"] >= 1.0) & (m["fallen"] == 0)
    ok = ok.reshape(len(its), -1)
    return {str(i): int(ok[j].sum()) for j, i in enumerate(its)}


def _figure(task: Task, path: Path, thetas: list[torch.Tensor], titles: list[str], ncols: int) -> None:
    images = [task.env.render(th) for th in thetas]
    atomic_save(lambda p: save_pose_grid(p, images, titles, ncols=ncols), path)


def _title(task: Task, theta: torch.Tensor, label: str) -> str:
    td = task.env._local(1).episode(theta.to(torch.float32).unsqueeze(0))
    m = metrics(td.unsqueeze(0), None)
    fell = " fell" if m["fallen"].item() else ""
    return f"{label}: foot {100 * m['left_foot_height'].item():.1f} cm, {m['held_seconds'].item():.1f} s{fell}"


def render_figures(task: Task, recorder: PoseRecorder, out: Path, algo: str) -> list[Path]:
    """final_pose.png (Fig. 4.5/4.6), first_iterations.png (Fig. 4.7), grid.png (Fig. 4.8)."""
    means = recorder.means.get(algo, {})
    if not means:
        return []
    written = []
    last = max(means)
    trials = min(FIGURE_TRIALS, means[last].shape[0])
    final = [means[last][b] for b in range(trials)]
    _figure(task, out / "final_pose.png", final,
            [_title(task, th, f"trial {b}, iteration {last}") for b, th in enumerate(final)], ncols=trials)
    written.append(out / "final_pose.png")
    its = [i for i in FIRST_ITERATIONS if i in means]
    first = [means[i][0] for i in its]
    _figure(task, out / "first_iterations.png", first,
            [_title(task, th, f"iteration {i}") for i, th in zip(its, first)], ncols=len(its))
    written.append(out / "first_iterations.png")
    its = [i for i in GRID_ITERATIONS if i in means]
    grid = [means[i][b] for b in range(trials) for i in its]
    labels = [f"trial {b}, it. {i}" for b in range(trials) for i in its]
    _figure(task, out / "grid.png", grid, [_title(task, th, lab) for th, lab in zip(grid, labels)],
            ncols=len(its))
    written.append(out / "grid.png")
    return written


def run(cfg, out, *, progress: bool = True, workers: int = 2, resume: bool = False, **sim_kwargs) -> dict:
    """``torch-pepper nao``: results.json, final_pose.png, first_iterations.png, grid.png in ``out``.

    A worker that dies is retried once with fresh workers; a second death stops the run
    with the results so far in ``results.json`` (its ``"error"`` names the worker) and
    raises the ``RuntimeError`` (``--resume`` then continues from the last checkpoint).
    ``resume``: continue the run checkpointed in ``out``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recorder = PoseRecorder(cfg.iterations)
    task = make_task(workers, on_iteration=recorder, **sim_kwargs)
    try:
        results = run_task(task, cfg, out, progress=progress, resume=resume)  # saves a broken run itself
        if task.env.failures:
            results["recovered_failures"] = list(task.env.failures)
        for name in recorder.means:  # issue 4's success count after iterations 1..5, 10, 15, last
            results["algorithms"][name]["successes"] = success_counts(task, recorder, name)
        atomic_write_json(out / "results.json", results)
        algo = "pepper" if "pepper" in recorder.means else next(iter(recorder.means), None)
        if algo is not None:
            render_figures(task, recorder, out, algo)
    finally:
        task.env.close()
    return results
