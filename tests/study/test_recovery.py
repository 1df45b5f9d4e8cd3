"""What a process cut off half-way leaves is put right by the next one: a tell cut off before
it was counted, and an update cut off before its commit. The cut is an exception at that
point (the lock is then released; a lock left by a killed process is the concurrency test's)."""

from __future__ import annotations

import pytest

pytest.importorskip("optuna")
from optuna.storages import InMemoryStorage  # noqa: E402
from optuna.trial import TrialState  # noqa: E402

from torch_pepper.study import PolicyStudy, StudySpec  # noqa: E402
from torch_pepper.study.records import MEAN, REWARDS  # noqa: E402
from torch_pepper.study.report import history  # noqa: E402

SPEC = StudySpec(action_dim=2, steps=3, bases=2, rollouts=4, seed=2, algo="pepper", elites=2, init_variance=0.3,
                 temperature=1.0)


class Cut(Exception):
    """A process stopping at this point."""


def _rewards(r) -> list[float]:
    return [-abs(a[0] - 0.3) - abs(a[1]) for a in r.actions]


def _reference(iterations: int) -> list:
    study = PolicyStudy.create("ref", SPEC, InMemoryStorage())
    for _ in range(iterations * SPEC.rollouts):
        r = study.ask()
        study.tell(r.id, _rewards(r))
    return history(study)["means"]


def _cut(monkeypatch, study: PolicyStudy, method: str) -> None:
    """Make ``study.method`` stop (raise :class:`Cut`) after doing its work, once."""
    original = getattr(study, method)

    def stop(*args, **kwargs):
        monkeypatch.setattr(study, method, original)
        original(*args, **kwargs)
        raise Cut(method)

    monkeypatch.setattr(study, method, stop)


@pytest.mark.parametrize("where", ["_write_iteration", "set_rewards"])
def test_a_cut_off_tell_or_update_is_completed_by_the_next_process(monkeypatch, where):
    storage = InMemoryStorage()
    first = PolicyStudy.create("s", SPEC, storage)
    rs = [first.ask() for _ in range(SPEC.rollouts)]
    for r in rs[:-1]:
        first.tell(r.id, _rewards(r))
    if where == "set_rewards":  # stopped right after storing the rewards, before counting them
        original = first._count
        monkeypatch.setattr(first, "_count", lambda *a: (_ for _ in ()).throw(Cut("count")))
    else:  # the update wrote the new state, but stopped before its commit
        _cut(monkeypatch, first, where)
    with pytest.raises(Cut):
        first.tell(rs[-1].id, _rewards(rs[-1]))
    assert first.progress()["iteration"] == 0  # nothing committed yet
    if where == "set_rewards":
        monkeypatch.setattr(first, "_count", original)
    second = PolicyStudy.open("s", storage)
    r = second.ask(wait=10)  # puts it right first: counts, updates, closes
    assert second.updates == [0] and r.iteration == 1
    last = storage.get_trial(rs[-1].id)
    assert last.state == TrialState.COMPLETE and REWARDS in last.user_attrs and MEAN in last.user_attrs
    for _ in range(SPEC.rollouts - 1):
        second.tell(r.id, _rewards(r))
        r = second.ask()
    second.tell(r.id, _rewards(r))
    assert history(second)["means"] == _reference(2)
