"""Several robots, one study: 4 processes on the SQLite file and 2 through Optuna's gRPC proxy
(over 127.0.0.1) ask and tell at once while robots and the proxy are killed with SIGKILL at
random moments and started again. Checked from the storage afterwards: every iteration has
exactly ``H`` told rollouts, one per slot; no slot was handed out again while a copy was
pending; each update ran once; and the means equal those of the same study driven by one
process."""

from __future__ import annotations

import json
import multiprocessing
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
import torch

pytest.importorskip("optuna")
from optuna.storages import InMemoryStorage
from optuna.trial import TrialState

from torch_pepper.study import PolicyStudy, StudySpec
from torch_pepper.study.records import ITERATION, REWARDS, SLOT, UPDATED_TO
from torch_pepper.study.report import history

from ._robot import rewards, robot

ROOT = Path(__file__).resolve().parents[2]
SPEC = StudySpec(action_dim=3, steps=4, bases=2, rollouts=8, seed=5, init_variance=0.05)
ITERATIONS, LEASE, TIMEOUT = 12, 2.0, 3.0
ENV = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
FORK = multiprocessing.get_context("fork")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_robot(url: str, log: Path):
    """A robot process, forked from this one (the library already imported: no seconds of imports)."""
    proc = FORK.Process(target=robot, args=(url, "shared", ITERATIONS, LEASE, TIMEOUT, str(log)), daemon=True)
    proc.start()
    return proc


def _kill(proc) -> None:
    """SIGKILL ``proc`` (a forked robot or the proxy's subprocess) if it still runs, and reap it."""
    try:
        os.kill(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.join() if hasattr(proc, "join") else proc.wait()


def _start_proxy(sqlite: str, port: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "torch_pepper", "study", "serve", "shared", "--storage", sqlite,
                             "--port", str(port)], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.1)
    raise RuntimeError("the gRPC proxy did not start")


def _reference_means() -> list:
    study = PolicyStudy.create("one", SPEC, InMemoryStorage())
    for _ in range(ITERATIONS * SPEC.rollouts):
        r = study.ask()
        study.tell(r.id, rewards(r.actions))
    return history(study)["means"]


def _check_slots(trials) -> None:
    """Per (iteration, slot): one told trial, the others failed, none started while another was pending."""
    by_slot = defaultdict(list)
    for t in trials:
        if ITERATION in t.user_attrs and t.user_attrs[ITERATION] < ITERATIONS:
            by_slot[t.user_attrs[ITERATION], t.user_attrs[SLOT]].append(t)
    assert len(by_slot) == ITERATIONS * SPEC.rollouts
    for key, copies in by_slot.items():
        told = [t for t in copies if t.state == TrialState.COMPLETE and REWARDS in t.user_attrs]
        assert len(told) == 1, f"{key}: {len(told)} told rollouts"
        assert all(t.state == TrialState.FAIL for t in copies if t is not told[0]), key
        copies.sort(key=lambda t: t.datetime_start)
        for a, b in zip(copies, copies[1:]):
            assert a.datetime_complete is not None and a.datetime_complete <= b.datetime_start, \
                f"{key}: rollout {b.number} handed out while {a.number} was pending"


def test_robots_and_proxy_killed_at_random(tmp_path):
    import torch_pepper.search  # noqa: F401  (the robots fork with it imported)

    torch.set_num_threads(1)
    sqlite, port = f"sqlite:///{tmp_path}/shared.db", _free_port()
    grpc = f"grpc://127.0.0.1:{port}"
    PolicyStudy.create("shared", SPEC, sqlite)
    proxy = _start_proxy(sqlite, port)
    urls = [sqlite] * 4 + [grpc] * 2
    logs = [tmp_path / f"robot{i}.jsonl" for i in range(len(urls))]
    robots = [_start_robot(u, log) for u, log in zip(urls, logs)]
    rng, kills, start = random.Random(0), 0, time.monotonic()
    # the kills land at rollouts drawn over the first two thirds of the study, whatever the
    # machine's speed: at most one poll (20 ms) after the study has got there
    total = ITERATIONS * SPEC.rollouts
    at = sorted(rng.sample(range(2, 2 * total // 3), 12))
    study = PolicyStudy.open("shared", sqlite)
    try:
        while (progress := study.progress())["iteration"] < ITERATIONS:
            assert time.monotonic() - start < 90, f"stuck at {progress}"
            if kills < len(at) and progress["iteration"] * SPEC.rollouts + len(progress["told"]) >= at[kills]:
                i = rng.randrange(len(robots) + 1)
                if i == len(robots):  # the proxy
                    _kill(proxy)
                    proxy = _start_proxy(sqlite, port)
                else:
                    _kill(robots[i])
                    robots[i] = _start_robot(urls[i], logs[i])
                kills += 1
            for i, r in enumerate(robots):  # one that ended early (e.g. the proxy was away) starts again
                if not r.is_alive() and study.progress()["iteration"] < ITERATIONS:
                    robots[i] = _start_robot(urls[i], logs[i])
            time.sleep(0.02)
    finally:
        for p in [*robots, proxy]:
            _kill(p)
    assert kills >= 10, kills
    trials = study.storage.get_all_trials(study.study_id, deepcopy=False)
    _check_slots(trials)
    updates = [t.user_attrs[UPDATED_TO] for t in trials if UPDATED_TO in t.user_attrs]
    assert sorted(updates) == list(range(1, ITERATIONS + 1))  # each iteration's update once
    told = [json.loads(line) for log in logs for line in log.read_text().splitlines() if line.strip()]
    updated = [e["iteration"] for e in told if e.get("updated")]
    assert len(updated) == len(set(updated)), "an iteration was updated by two processes"
    assert history(study)["means"][: ITERATIONS + 1] == _reference_means()
