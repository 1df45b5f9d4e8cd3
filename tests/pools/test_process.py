"""``ProcessPool`` (``pools/process.py``): picklable units in spawned processes, their results
by key, their news, and a unit's exception raised after ``failed`` is told."""

import pytest

from tests.pools.units import Fail, Square
from torch_pepper.pools.process import ProcessPool


def test_units_run_in_other_processes_and_their_results_and_news_arrive_by_key():
    done, news = {}, []
    ProcessPool(2).run({"a": Square(2), "b": Square(3), "c": Square(4)}, done=done.__setitem__,
                       news=lambda key, value: news.append((key, value)))
    assert done == {"a": 4, "b": 9, "c": 16}
    assert sorted(news) == [("a", ("started", 2)), ("b", ("started", 3)), ("c", ("started", 4))]


def test_a_units_exception_is_raised_after_failed_is_told():
    done, failed = {}, []
    with pytest.raises(ValueError, match="the unit failed") as raised:
        ProcessPool(2).run({"ok": Square(5), "bad": Fail()}, done=done.__setitem__,
                           failed=lambda key, exc: failed.append((key, exc)))
    assert len(failed) == 1 and failed[0][0] == "bad"
    assert isinstance(failed[0][1], ValueError) and str(failed[0][1]) == str(raised.value)
    assert "bad" not in done


def test_no_units_start_no_workers_and_the_worker_count_is_checked():
    ProcessPool(2).run({}, done=lambda key, result: pytest.fail("no unit ran"))
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be a whole number"):
            ProcessPool(bad)
