"""Trivial units of work for ``test_pool.py``: at module level, so that the pool's spawned
workers can unpickle them."""

import time


class Square:
    """Reports that it started, then returns ``x * x``."""

    def __init__(self, x):
        self.x = x

    def __call__(self, report):
        report(("started", self.x))
        time.sleep(0.5)  # the news reaches the parent before the result
        return self.x * self.x


class Fail:
    """Raises a ``ValueError`` naming itself."""

    def __call__(self, report):
        raise ValueError("the unit failed")
