"""``torch-pepper gym ENV_ID``: :func:`torch_pepper.train` on a Gymnasium env, with its figures.

Writes ``results.json``, ``policies.pt`` (each algorithm's final mean policies), ``curves.png``
and, where the env renders (MuJoCo's ``rgb_array``), ``frames.png``: a strip of frames of the
final evaluation episode of the first algorithm's best trial.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

from ..playback.saved_policy import MeanPolicyActor, load_policy

#: frames in ``frames.png``
FRAMES = 8


def run(cfg, out, *, progress: bool = True, resume: bool = False, logger=None, workers: int = 1,
        cluster: str | None = None) -> dict:
    """Train every algorithm of ``cfg`` on ``cfg.extra["env_id"]``; see the module docstring.

    ``cfg.extra``: ``env_id`` and :class:`~torch_pepper.experiment.train_config.TrainConfig`'s own
    settings (``features``, ``max_steps``, ``weighting``, ``temperature``, ``space``, ...).
    ``workers``, ``cluster``: where the rollouts are played (:func:`~torch_pepper.train`'s).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo renders offscreen, without a display
    from ..envs.gym import GymFactory
    from ..experiment.train import train
    from ..experiment.train_config import TrainConfig
    from ..plotting import plot_curves

    out, env_id = Path(out), cfg.extra["env_id"]
    results = train(GymFactory(env_id), config=TrainConfig.from_run_config(cfg), out=out, resume=resume,
                    progress=progress, logger=logger, extra={"env_id": env_id}, name="gym", workers=workers,
                    cluster=cluster)
    plot_curves(results, out / "curves.png", ylabel="return of the mean policy")
    algo = next(iter(results["algorithms"]))
    from ..playback.play import NoFramesError

    try:
        draw_frames(load_policy(out, algo), out / "frames.png", title=f"{env_id}: {algo}")
    except NoFramesError as exc:  # an env without rgb_array: the figure is an extra
        print(f"torch-pepper: no frames.png: {exc}", file=sys.stderr)
    except Exception as exc:  # no OpenGL
        print(f"torch-pepper: no frames.png ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})",
              file=sys.stderr)
    return results


def draw_frames(actor: MeanPolicyActor, path: Path, title: str, frames: int = FRAMES) -> Path:
    """Replay the final evaluation episode of ``actor`` (a :func:`~torch_pepper.load_policy`
    actor of a Gymnasium env: the same seed, so the same return) and save ``frames`` rendered
    frames, evenly spread over the episode (all of them if it is shorter), as one strip."""
    from ..playback.play import play_episodes
    from ..plotting.nao import save_pose_grid

    (episode,) = play_episodes(actor.env, actor, episodes=1, seed=actor.seed)  # its length, to spread the frames
    picks = sorted(set(torch.linspace(0, episode.length - 1, frames).round().long().tolist()))
    (episode,) = play_episodes(actor.env, actor, episodes=1, seed=actor.seed, frames_at=set(picks))
    suptitle = f"{title}, trial {actor.trial}: return {episode.total:.4g} over {episode.length} steps"
    return save_pose_grid(path, list(episode.frames.values()), [f"step {t}" for t in episode.frames],
                          ncols=min(len(picks), 4), suptitle=suptitle)
