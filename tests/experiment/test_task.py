"""``Task`` (``experiment/task.py``)."""

import pytest
import torch

from torch_pepper.experiment import Task

torch.set_num_threads(1)


def test_a_hook_without_state_is_refused():
    with pytest.raises(TypeError, match="state_dict"):
        Task(name="t", env=None, action_dim=1, feature_dim=1, on_iteration=lambda *a: None)
