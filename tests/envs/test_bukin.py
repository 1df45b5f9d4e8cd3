"""Bukin's function N. 6 and its env (``envs/bukin.py``)."""

import torch

from torch_pepper.envs.bukin import BukinEnv, bukin6
from torch_pepper.tasks.bukin import ridge_angle_deg

torch.set_num_threads(1)


def test_bukin_function_and_env():
    assert bukin6(torch.tensor([-10.0, 1.0], dtype=torch.float64)).item() < 1e-6
    # on the ridge y = 0.01 x^2 only the |x + 10| term is left
    assert abs(bukin6(torch.tensor([-12.0, 1.44], dtype=torch.float64)).item() - 0.02) < 1e-6
    assert abs(bukin6(torch.tensor([-10.0, 1.04])).item() - 20.0) < 1e-3
    td = BukinEnv().episode(torch.tensor([[[-10.0], [1.04]], [[-12.0], [1.44]]], dtype=torch.float64))
    assert torch.allclose(td["next", "reward"].flatten(), -torch.tensor([20.0, 0.02], dtype=torch.float64), atol=1e-6)
    assert ridge_angle_deg(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0])).item() == 90.0
