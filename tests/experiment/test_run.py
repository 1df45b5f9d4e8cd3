"""``run_task`` (``experiment/run.py``) checks its configuration when the run starts."""

import pytest
import torch

from tests.helpers import small_config
from torch_pepper.experiment import run_task
from torch_pepper.tasks import arm as arm_task

torch.set_num_threads(1)


def test_a_setting_changed_after_the_config_was_made_is_checked_when_the_run_starts(tmp_path):
    cfg = small_config()
    cfg.trials = 0
    with pytest.raises(ValueError, match="RunConfig.trials"):
        run_task(arm_task.make_task(num_joints=5), cfg, tmp_path / "a", progress=False)
    assert not (tmp_path / "a").exists()
