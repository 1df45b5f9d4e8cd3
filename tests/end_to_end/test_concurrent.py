"""Runs side by side: a second run into a folder in use is refused, and the lock of a killed
run is taken over."""

import pytest
import torch

from tests.helpers import another_run_holds, killed_while_publishing, small_config
from torch_pepper.experiment import run_task
from torch_pepper.experiment.storage import LOCK_NAME, FolderInUseError
from torch_pepper.tasks import arm as arm_task

torch.set_num_threads(1)


def test_a_second_run_into_a_folder_in_use_is_refused_and_leaves_it_alone(tmp_path):
    run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)
    with another_run_holds(tmp_path) as pid:
        before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
        for resume in (False, True):
            with pytest.raises(FolderInUseError, match=f"in use by the run of process {pid}") as caught:
                run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False, resume=resume)
            assert isinstance(caught.value, RuntimeError) and "\n" not in str(caught.value)
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert not (tmp_path / LOCK_NAME).exists()  # the other process removed its lock at its end


def test_the_lock_of_a_killed_run_is_taken_over_with_a_warning(tmp_path):
    def run():
        run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False)

    killed_while_publishing("checkpoint.pt", 2, run)
    dead = int((tmp_path / LOCK_NAME).read_text())
    with pytest.warns(RuntimeWarning, match=f"left by process {dead}, which is no longer running") as caught:
        run_task(arm_task.make_task(num_joints=5), small_config(), tmp_path, progress=False, resume=True)
    assert len([w for w in caught if "no longer running" in str(w.message)]) == 1
    assert not (tmp_path / LOCK_NAME).exists()
