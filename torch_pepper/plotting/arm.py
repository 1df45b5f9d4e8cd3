"""The arm's figures: its configurations over a movement and the target ellipse (Fig. 4.1)."""

from __future__ import annotations

from pathlib import Path

import torch

from ..envs.arm import ellipse_target
from ..envs.arm_kinematics import planar_joint_positions
from .curves import pyplot, save_figure

__all__ = ["draw_arm", "plot_arm"]


def draw_arm(ax, joint_angles: torch.Tensor, target: torch.Tensor, every: int = 5):
    """Draw the arm's configurations over a movement (thesis Fig. 4.1).

    Every ``every``-th configuration (and the last) as a line through the joints with joint
    dots, light (early) to dark (late); the target trajectory in red; the end-effector's path
    as a dashed line. Equal aspect.

    Args:
        ax: a matplotlib ``Axes``.
        joint_angles: ``(T, N)`` joint angles in radians (e.g. ``episode(theta)["action"]``).
        target: ``(T, 2)`` target points (e.g. :func:`~torch_pepper.envs.arm.ellipse_target`).
        every: draw one configuration out of ``every``.

    Returns:
        ``ax``.
    """
    import matplotlib.pyplot as plt  # lazy; draws into the caller's axes, whatever their backend

    q = torch.as_tensor(joint_angles).detach().to("cpu", torch.float64)
    tgt = torch.as_tensor(target).detach().to("cpu", torch.float64)
    pos = planar_joint_positions(q)  # (T, N + 1, 2)
    T = pos.shape[0]
    shown = list(range(0, T, max(int(every), 1)))
    if shown[-1] != T - 1:
        shown.append(T - 1)
    cmap = plt.get_cmap("Greys")
    for k, t in enumerate(shown):
        shade = 0.25 + 0.75 * (k / max(len(shown) - 1, 1))
        first_or_last = k in (0, len(shown) - 1)
        ax.plot(
            pos[t, :, 0].numpy(),
            pos[t, :, 1].numpy(),
            "-o",
            color=cmap(shade),
            markersize=2.5,
            linewidth=1.0,
            zorder=1,
            label=(f"arm at step {t + 1} ({'light' if k == 0 else 'dark'})" if first_or_last else None),
        )
    ax.plot(tgt[:, 0].numpy(), tgt[:, 1].numpy(), "-", color="red", linewidth=1.5, label="target ellipse",
            zorder=2)
    ax.plot(
        pos[:, -1, 0].numpy(),
        pos[:, -1, 1].numpy(),
        "--",
        color="tab:blue",
        linewidth=1.2,
        label="end-effector path",
        zorder=3,
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x (links)")
    ax.set_ylabel("y (links)")
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    return ax


def plot_arm(env, theta: torch.Tensor, path: Path, title: str) -> None:
    """Fig. 4.1 for one parameter matrix, written as a PNG to ``path``.

    Args:
        env: an :class:`~torch_pepper.envs.ArmTrackingEnv` (its ``episode`` gives the movement).
        theta: ``(N, p)``, the policy's parameters (e.g. a trial's final mean ``M``).
        path: the PNG's path (written atomically).
        title: the first title line; the second gives the mean end-effector error.
    """
    td = env.episode(theta.unsqueeze(0))[0]  # [T]
    q = td["action"]  # (T, N)
    fig, ax = pyplot().subplots(figsize=(10, 4.4))
    draw_arm(ax, q.cpu(), ellipse_target(env.num_joints, env.horizon).cpu(), every=5)
    err = td["next", "distance"].mean().item()
    ax.set_title(f"{title}\nmean end-effector distance to the target {err:.3f} links (every 5th step drawn)")
    fig.tight_layout()
    save_figure(fig, path)
