"""A command stopped by ``SIGINT``, ``SIGTERM`` or ``SIGHUP`` mid-iteration: the one line that
says how to resume, its workers shut down (no leaked semaphore), exit code 130 or
``128 + signum``, and the resume ends with the uninterrupted run's ``results.json``."""

import json
import os
import signal
import subprocess
import sys

import pytest
import torch

from tests.helpers import signal_at_checkpoint, strip_seconds

torch.set_num_threads(1)

STOPS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP]
CODES = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}
CMD = [sys.executable, "-m", "torch_pepper"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
QUIET = ["--checkpoint-every", "0", "--no-progress", "--logger", "none"]
RUNS = {
    "bukin": (["bukin", "--trials", "4", "--iterations", "150", *QUIET], "pepper", 10),
    "gym": (["gym", "InvertedPendulum-v5", "--workers", "2", "--trials", "2", "--iterations", "8",
             "--rollouts", "4", "--max-steps", "100", *QUIET], "pepper-adaptive", 2),
}


def needs(task):
    if task == "gym":
        pytest.importorskip("gymnasium")  # the [gym] extra
        pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    done = {}

    def results(task):
        if task not in done:
            out = tmp_path_factory.mktemp(task)
            subprocess.run(CMD + RUNS[task][0] + ["--out", str(out)], check=True, env=ENV, capture_output=True)
            done[task] = json.loads((out / "results.json").read_text())
        return done[task]

    return results


# every signal on one task; on the gym run with worker processes SIGTERM (SIGHUP takes its
# handler, and SIGINT reaches the same KeyboardInterrupt path, which bukin's runs check)
CASES = [("bukin", s) for s in STOPS] + [("gym", signal.SIGTERM)]


@pytest.mark.parametrize(("task", "signum"), CASES, ids=lambda c: c if isinstance(c, str) else signal.Signals(c).name)
def test_a_stopped_command_says_how_to_resume_and_resumes_exactly(tmp_path, uninterrupted, task, signum):
    needs(task)
    args, algo, at = RUNS[task]
    cut = tmp_path / "cut"
    proc = subprocess.Popen(CMD + args + ["--out", str(cut)], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        signal_at_checkpoint(proc, cut / "checkpoint.pt", algo, at, signum)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == CODES[signum], err
    hint = f"torch-pepper: interrupted; continue with: torch-pepper {task} --resume {cut}"
    assert err.strip().splitlines()[-1] == hint
    assert "leaked" not in err and "Traceback" not in err, err
    subprocess.run(CMD + [task, "--resume", str(cut), "--no-progress", "--logger", "none"], check=True, env=ENV,
                   capture_output=True)
    assert strip_seconds(json.loads((cut / "results.json").read_text())) == strip_seconds(uninterrupted(task))
