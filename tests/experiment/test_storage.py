"""Atomic writes and checkpoint throttling (``experiment/storage.py``)."""

import json

import pytest
import torch

from torch_pepper.experiment import storage
from torch_pepper.experiment.storage import atomic_write_json

torch.set_num_threads(1)


def test_atomic_write_keeps_the_old_file_when_interrupted(tmp_path):
    path = tmp_path / "results.json"
    atomic_write_json(path, {"a": 1})

    with pytest.raises(TypeError):  # json.dump fails half-way: an object it cannot write
        atomic_write_json(path, {"a": 2, "b": object()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert list(tmp_path.iterdir()) == [path]


class FakeClock:
    """``time.monotonic`` under the test's control; a write costs ``cost`` seconds of it."""

    def __init__(self, cost=0.0):
        self.now, self.cost, self.written = 100.0, cost, []

    def __call__(self):
        return self.now

    def write(self, payload):
        self.now += self.cost
        self.written.append(payload)


def throttle(monkeypatch, every, cost=0.0):
    clock = FakeClock(cost)
    monkeypatch.setattr(storage.time, "monotonic", clock)
    return clock, storage.Throttle(every, clock.write)


def test_throttle_writes_at_most_every_every_seconds(monkeypatch):
    clock, write = throttle(monkeypatch, every=5.0)
    for t, payload in [(101.0, "a"), (104.9, "b"), (105.0, "c"), (107.0, "d"), (109.9, "e"), (110.0, "f"),
                       (125.0, "g"), (125.1, "h")]:
        clock.now = t
        write(payload)
    assert clock.written == ["c", "f", "g"]  # 5 s after the start, then 5 s after each write


def test_throttle_waits_ten_times_its_own_cost(monkeypatch):
    clock, write = throttle(monkeypatch, every=1.0, cost=0.5)
    clock.now = 101.0
    write("a")  # written, ends at 101.5: the next waits 10 x 0.5 s, not 1 s
    for t, payload in [(102.5, "b"), (106.4, "c"), (106.5, "d"), (107.5, "e"), (112.0, "f")]:
        clock.now = t
        write(payload)
    assert clock.written == ["a", "d", "f"]


def test_throttle_always_writes_when_forced_or_every_is_zero(monkeypatch):
    clock, write = throttle(monkeypatch, every=60.0, cost=2.0)
    for payload in "abc":
        write(payload, force=True)
    write("d")  # not forced: within the minute
    assert clock.written == ["a", "b", "c"]
    clock, write = throttle(monkeypatch, every=0, cost=2.0)
    for payload in "abc":
        write(payload)
    assert clock.written == ["a", "b", "c"]
