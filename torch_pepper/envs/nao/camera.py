"""Pictures of a :class:`~torch_pepper.envs.nao.NaoSim`: pybullet's TinyRenderer through a
camera that follows the torso (no display needed)."""

from __future__ import annotations

import numpy as np

from . import loader

__all__ = ["render", "render_episode", "render_posture"]


def render(sim, width: int = 320, height: int = 240, *, yaw: float = 35.0, pitch: float = -12.0,
           distance: float = 0.85) -> np.ndarray:
    """The current scene of ``sim``, ``(height, width, 3)`` uint8."""
    p, k = loader.pybullet, {"physicsClientId": sim.cid}
    tpos, _ = sim.torso_pose()
    target = [float(tpos[0]), float(tpos[1]), 0.25]
    view = p.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0, 2, **k)
    proj = p.computeProjectionMatrixFOV(50, width / height, 0.05, 5.0, **k)
    img = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER, **k)
    rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))
    return np.ascontiguousarray(rgba[:, :, :3])


def render_episode(sim, actions: np.ndarray, width: int = 320, height: int = 240) -> np.ndarray:
    """Image of the pose at the end of the episode of ``actions`` ``(T, 26)`` (or at its fall)."""
    sim.run_episode(actions)  # an element that fell is done: the later steps do nothing
    img = render(sim, width, height)
    loader.pybullet.restoreState(sim.stand_state, physicsClientId=sim.cid)
    return img


def render_posture(sim, offsets: np.ndarray, width: int = 320, height: int = 240) -> np.ndarray:
    """Image of the kinematic posture ``stand + offsets`` (26,) on the settled torso pose (no physics)."""
    p, k = loader.pybullet, {"physicsClientId": sim.cid}
    p.restoreState(sim.stand_state, **k)
    for jid, v in zip(sim.joint_ids, sim.targets_from_offsets(offsets)):
        p.resetJointState(sim.robot, jid, float(v), 0.0, **k)
    img = render(sim, width, height)
    p.restoreState(sim.stand_state, **k)
    return img
