"""The task registry (``tasks``): each task's module, entry point and import cost."""

from __future__ import annotations

import inspect
import subprocess
import sys
from importlib import import_module

import pytest
import torch

from torch_pepper.tasks import TASKS

torch.set_num_threads(1)


def test_registry_action_dims_are_the_tasks():
    from torch_pepper.tasks import arm, bukin

    assert TASKS["arm"].action_dim == arm.make_task().action_dim == 26
    assert TASKS["bukin"].action_dim == bukin.make_task().action_dim == 2


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_task_module_has_the_run_entry_point(name):
    params = inspect.signature(import_module(TASKS[name].module).run).parameters
    for key, default in (("progress", True), ("resume", False), ("logger", None)):
        assert params[key].kind is inspect.Parameter.KEYWORD_ONLY and params[key].default == default, key
    for option in TASKS[name].options:
        if not option.in_config:
            assert option.name in params, option.name


def test_task_modules_do_not_import_matplotlib():
    """The figure code lives in torch_pepper.plotting and imports matplotlib only when drawing."""
    code = (
        "import sys\n"
        "import torch_pepper.tasks.arm, torch_pepper.tasks.bukin, torch_pepper.plotting\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'pybullet'))\n"
        "print(' '.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"imported: {proc.stdout.strip()} {proc.stderr[-2000:]}"
