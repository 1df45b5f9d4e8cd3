"""The arm's figures (``plotting/arm.py``)."""

from __future__ import annotations

import torch

from torch_pepper.envs.arm import ArmTrackingEnv, ellipse_target
from torch_pepper.envs.arm_kinematics import (
    planar_forward_kinematics,
)
from torch_pepper.plotting import draw_arm, plot_arm

torch.set_num_threads(1)


def test_draw_arm():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = ArmTrackingEnv()
    theta = 0.1 * torch.randn(26, 19, generator=torch.Generator().manual_seed(0))
    td = env.episode(theta)
    target = ellipse_target(26, 50)
    fig, ax = plt.subplots()
    out = draw_arm(ax, td["action"], target, every=5)
    assert out is ax
    lines = ax.get_lines()
    assert len(lines) == 11 + 2  # t = 0, 5, ..., 45 and the last (49); the target; the tip path
    tip_path = lines[-1].get_xydata()
    torch.testing.assert_close(
        torch.as_tensor(tip_path), planar_forward_kinematics(td["action"].double()), rtol=0, atol=1e-5
    )
    assert torch.allclose(torch.as_tensor(lines[-2].get_xydata()), target.double())
    assert ax.get_aspect() == 1.0
    plt.close(fig)


def test_plot_arm_writes_png(tmp_path):
    env = ArmTrackingEnv(num_joints=5, num_features=3, horizon=8)
    plot_arm(env, 0.1 * torch.ones(5, 3), tmp_path / "arm.png", title="five joints")
    data = (tmp_path / "arm.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert [f.name for f in tmp_path.iterdir()] == ["arm.png"]  # no temporary file left
