"""``torch-pepper gym ENV_ID``: :func:`torch_pepper.train` on a Gymnasium env, with its figures.

Writes ``results.json``, ``policies.pt`` (each algorithm's final mean policies), ``curves.png``
and, where the env renders (MuJoCo's ``rgb_array``), ``frames.png``: a strip of frames of the
best trial's final mean policy of the first algorithm.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

#: frames in ``frames.png``
FRAMES = 8


def run(cfg, out, *, progress: bool = True, resume: bool = False, logger=None) -> dict:
    """Train every algorithm of ``cfg`` on ``cfg.extra["env_id"]``; see the module docstring.

    ``cfg.extra``: ``env_id``, ``features``, ``max_steps``, ``weighting``, ``temperature``,
    ``space`` (None: derived, see :func:`torch_pepper.train`).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo renders offscreen, without a display
    from ..envs.gym import GymFactory
    from ..plotting import plot_curves
    from ..training import train

    out, x = Path(out), cfg.extra
    results = train(
        GymFactory(x["env_id"]), cfg.algos, x["features"], iterations=cfg.iterations, rollouts=cfg.rollouts,
        elites=cfg.elites, trials=cfg.trials, seed=cfg.seed, out=out, max_steps=x["max_steps"],
        latent_dim=cfg.latent_dim, init_variance=cfg.init_variance, weighting=x["weighting"],
        temperature=x["temperature"], space=x["space"], variance_floor=cfg.variance_floor, estep=cfg.estep,
        device=cfg.device, resume=resume, progress=progress, logger=logger, checkpoint_every=cfg.checkpoint_every,
        extra={"env_id": x["env_id"]}, name="gym",
    )
    plot_curves(results, out / "curves.png", ylabel="return of the mean policy")
    algo = next(iter(results["algorithms"]))
    try:
        draw_frames(x["env_id"], torch.load(out / "policies.pt")[algo], results["algorithms"][algo],
                    out / "frames.png", title=f"{x['env_id']}: {algo}")
    except Exception as exc:  # no OpenGL, an env without rgb_array: the figure is an extra
        print(f"torch-pepper: no frames.png ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})",
              file=sys.stderr)
    return results


@torch.no_grad()
def draw_frames(env_id: str, policy: dict, entry: dict, path: Path, title: str, frames: int = FRAMES) -> Path:
    """Play the best trial's mean policy once (``policy``: a ``policies.pt`` entry) and save
    ``frames`` rendered frames, evenly spread over the episode, as one strip."""
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import step_mdp

    from ..envs.features import ObservationFeatures, feature_transform, find_transform
    from ..envs.gym import GymFactory
    from ..plotting.nao import save_pose_grid

    best = int(torch.tensor(entry["final"]["return"]).argmax())
    theta, T = policy["mean"][best].to(torch.float64), policy["max_steps"]
    base = GymFactory(env_id, render_mode="rgb_array")(num_envs=1)
    env = TransformedEnv(base, feature_transform(policy["features"], max_steps=T), auto_unwrap=False)
    obs = find_transform(env, ObservationFeatures)
    env.observation_spec  # builds the transforms' specs
    if obs is not None and policy["loc"] is not None:
        obs.set_statistics(policy["loc"][best], policy["scale"][best])
    every = max(1, T // (8 * frames))  # frames kept while playing: at most 8x those shown
    played, total = {}, 0.0  # step -> its frame, before its action
    td = env.reset()
    spec = env.action_spec
    for t in range(T):
        played[t] = base._env.render()[0]
        if (t - 1) % every:  # keep the last step's frame and every `every`-th one
            played.pop(t - 1, None)
        a = theta @ td.get("features").reshape(-1).to(theta.dtype)
        td.set("action", spec.project(a.reshape(spec.shape).to(spec.dtype)))  # within the action bounds
        td = env.step(td)
        total += float(td.get(("next", "reward")).sum())
        if bool(td.get(("next", "done")).any()):
            break
        td = step_mdp(td)
    env.close()
    kept = sorted(played)
    pick = sorted(set(torch.linspace(0, len(kept) - 1, frames).round().long().tolist()))
    images = [played[kept[i]] for i in pick]
    titles = [f"step {kept[i]}" for i in pick]
    titles[0] = f"{title}: return {total:.0f} over {kept[-1] + 1} steps; step 0"
    return save_pose_grid(path, images, titles, ncols=min(len(images), 4))
