"""A saved run's mean policy (:func:`torch_pepper.load_policy`) played on its Gymnasium env,
its return and, if asked, its frames (:func:`play_episodes`): what ``torch-pepper play`` and
``torch-pepper gym``'s ``frames.png`` show."""

from __future__ import annotations

import os
from collections.abc import Container
from dataclasses import dataclass, field
from typing import Any

import torch

from ..envs.gym import GymFactory
from .saved_policy import MeanPolicyActor

__all__ = ["Episode", "NoFramesError", "play_episodes", "renders_rgb_array"]


class NoFramesError(ValueError):
    """Frames were asked of an env that does not render ``rgb_array`` frames."""


def renders_rgb_array(env_id: str) -> bool:
    """Whether ``env_id``'s env lists ``rgb_array`` among its ``render_modes`` (its metadata),
    asked of a copy built without a render mode (so Gymnasium warns of nothing)."""
    env = GymFactory(env_id)(num_envs=1)
    try:
        return "rgb_array" in (env._env.metadata.get("render_modes") or ())
    finally:
        env.close()


@dataclass
class Episode:
    """One played episode: its return, its length in steps, its seed and, when rendered, its
    frames ``{t: (H, W, 3) uint8}`` (frame ``t`` shows the state action ``t`` saw) at the
    env's ``fps`` (its ``render_fps``)."""

    total: float
    length: int
    seed: int
    frames: dict[int, Any] = field(default_factory=dict)
    fps: float = 30.0


@torch.no_grad()
def play_episodes(env_id: str, actor: MeanPolicyActor, *, episodes: int, seed: int,
                  frames_at: Container[int] | None = None) -> list[Episode]:
    """Play ``actor`` for ``episodes`` episodes of at most ``actor.max_steps`` steps on a fresh
    one-copy ``GymFactory(env_id)`` each (the env ``torch-pepper gym`` trains on), seeded
    ``seed``, ``seed + 1``, ...; with ``frames_at`` (the steps to keep, e.g. ``range(0, T, 4)``),
    MuJoCo renders offscreen (``MUJOCO_GL=egl`` unless set) and those steps' frames are kept; an
    env that does not render ``rgb_array`` frames raises :class:`NoFramesError` before it plays."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if frames_at is not None and not renders_rgb_array(env_id):
        raise NoFramesError(f"{env_id} does not render rgb_array frames")
    make = GymFactory(env_id, **({} if frames_at is None else {"render_mode": "rgb_array"}))
    played = []
    for i in range(episodes):
        env = make(num_envs=1)
        frames: dict[int, Any] = {}
        step = 0

        def keep(_env=None, td=None) -> None:  # at the start, then as torchrl's rollout callback after each step
            nonlocal step
            # after the step that ended the episode the vector env shows the next one's start
            ended = td is not None and bool(td.get("done").any())
            if frames_at is not None and step in frames_at and not ended:
                frame = env._env.render()
                if frame is None or frame[0] is None:  # render_modes claims rgb_array, render() gives none
                    raise NoFramesError(f"{env_id} does not render rgb_array frames")
                frames[step] = frame[0]
            step += 1

        try:
            env.set_seed(seed + i)
            start = env.reset()
            keep()
            td = env.rollout(actor.max_steps, actor, auto_reset=False, tensordict=start, callback=keep)
            fps = env._env.metadata.get("render_fps", 30)
        finally:
            env.close()
        played.append(Episode(float(td.get(("next", "reward")).double().sum()), td.shape[-1], seed + i, frames, fps))
    return played
