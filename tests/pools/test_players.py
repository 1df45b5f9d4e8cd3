"""PlayerPool's queue (play_each): results in order, each worker taking the next item when it
is free, and failures that name the worker and the item."""

import os
import signal
import time

import pytest

from torch_pepper.pools.players import PlayerPool


class Sleeper:
    """A player that sleeps ``item`` seconds and says which process played the item."""

    def __init__(self, m: int) -> None:
        self.m = m

    def __call__(self, item):
        if item < 0:
            raise ValueError("a negative item")
        time.sleep(item)
        return item, os.getpid(), self.m


def build(m):
    return Sleeper(m)


@pytest.fixture
def pool():
    with PlayerPool(2, build, label="test pool") as p:
        yield p


def test_queue_returns_in_order_and_keeps_every_worker_busy(pool):
    items = [0.6] + [0.02] * 8
    out = pool.play_each(items, 3, [f"item {j}" for j in range(len(items))], "a call of 9 items")
    assert [o[0] for o in out] == items and {o[2] for o in out} == {3}
    assert set(pool.worker_pids) == {o[1] for o in out}
    # the other worker took every short item while the first slept: a queue, not a split
    assert all(o[1] != out[0][1] for o in out[1:]), [o[1] for o in out]
    # fewer items than workers
    assert [o[0] for o in pool.play_each([0.0], 3, ["item 0"], "a call of 1 item")] == [0.0]


def test_a_failing_item_and_a_dead_idle_worker_are_named(pool):
    with pytest.raises(RuntimeError, match=r"test pool worker \d \(pid \d+\) failed while item 2(.|\n)*a negative item"):
        pool.play_each([0.0, 0.0, -1.0, 0.0], 1, [f"item {j}" for j in range(4)], "a call of 4 items")
    assert pool.worker_pids == []  # stopped; the next call starts fresh workers
    pool.start(1)
    victim = pool.worker_pids[1]
    os.kill(victim, signal.SIGKILL)
    pool.worker_processes[1].join(5)
    with pytest.raises(RuntimeError, match=rf"worker 1 \(pid {victim}, exit code -9\) died while idle between calls "
                                           r"\(found dead before a call of 1 item\)"):
        pool.play_each([0.0], 1, ["item 0"], "a call of 1 item")
