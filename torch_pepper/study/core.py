"""A policy search as an Optuna study that robots drive by ask and tell: :class:`PolicyStudy`.

One Optuna trial is one rollout (not one learner, as "trial" means in ``torch-pepper
arm --trials``). Where the work is done: :meth:`PolicyStudy.tell` counts a rollout, and the
tell that completes an iteration runs :meth:`PolicyStudy._update` -- the search rebuilt from
its state in the storage, its ``H`` rollouts re-asked (they equal the ones handed out),
told, and the new state and the next iteration's rollouts written back. Every ask, tell and
update runs under the study's :class:`~.lock.StorageLock`, and first :meth:`_recover` puts
right what a killed process left (see :mod:`.records`).
"""

from __future__ import annotations

import sys
import time
from typing import Any

from .bookkeeping import Bookkeeping
from .connect import connect, default_url, read_blob, write_blob
from .lock import StorageLock
from .records import (
    DEADLINE,
    FAIL_REASON,
    ITERATION,
    PROGRESS,
    REWARDS,
    SLOT,
    SPEC,
    THETA,
    Rollout,
    checked_rewards,
)
from .spec import StudySpec

__all__ = ["PolicyStudy", "RolloutError"]


class RolloutError(ValueError):
    """A rollout id that cannot be told (unknown, told already, handed out again)."""


def _state_key(buffer: int) -> str:
    return f"state{buffer}"


def _rollouts_key(buffer: int) -> str:
    return f"rollouts{buffer}"


class PolicyStudy(Bookkeeping):
    """The study ``name`` in ``storage`` (a URL, see :func:`~.connect.connect`, or an Optuna
    storage object). Build it with :meth:`create` or :meth:`open`.

    Attributes:
        name, spec (:class:`StudySpec`), storage, study_id.
        updates: the iterations this object's process updated (a log, for tests and tools).
    """

    def __init__(self, name: str, storage, study_id: int, spec: StudySpec, *, lease: float = 30.0) -> None:
        self.name, self.storage, self.study_id, self.spec, self.lease = name, storage, study_id, spec, lease
        self.updates: list[int] = []
        self._attrs: tuple[tuple, dict] | None = None  # ((iteration, buffer), study system attrs) last read
        self._parsed: tuple[tuple, dict] | None = None  # ((iteration, buffer), its rollouts) last read
        self._open: dict = {}  # the pending rollouts :meth:`_recover` found, by trial id

    # ------------------------------------------------------------- making, opening
    @staticmethod
    def _storage(name: str, storage, retry: float):
        if storage is None or isinstance(storage, str):
            return connect(storage or default_url(name), retry=retry)
        return storage

    @classmethod
    def create(cls, name: str, spec: StudySpec, storage=None, *, lease: float = 30.0,
               retry: float = 60.0) -> PolicyStudy:
        """Make the study (its initial state and first rollouts), or open it if it exists
        with the same ``spec``; a ValueError lists the settings that differ."""
        from optuna.exceptions import DuplicatedStudyError
        from optuna.study import StudyDirection

        store = cls._storage(name, storage, retry)
        with StorageLock(store, name, lease=lease):
            try:
                sid = store.create_new_study([StudyDirection.MAXIMIZE], name)
            except DuplicatedStudyError:
                sid = store.get_study_id_from_name(name)
            attrs = store.get_study_user_attrs(sid)
            if PROGRESS in attrs:  # made before: the same settings?
                return cls._checked(name, store, sid, attrs, spec, lease)
            store.set_study_user_attr(sid, SPEC, spec.to_dict())
            study = cls(name, store, sid, spec, lease=lease)
            search = spec.build_search()
            study._write_iteration(0, 0, search.state_dict(), search.ask()[0])
            store.set_study_user_attr(sid, PROGRESS, {"iteration": 0, "told": {}, "buffer": 0})
            return study

    @classmethod
    def open(cls, name: str, storage=None, *, spec: StudySpec | None = None, action_dim: int | None = None,
             steps: int | None = None, lease: float = 30.0, retry: float = 60.0) -> PolicyStudy:
        """The existing study; with ``spec``, ``action_dim`` or ``steps`` given, a ValueError
        unless they equal the study's."""
        store = cls._storage(name, storage, retry)
        try:
            sid = store.get_study_id_from_name(name)
        except KeyError:
            raise ValueError(f"there is no study {name!r} in this storage; make it with "
                             f"torch-pepper study create {name} --action-dim d --steps T") from None
        attrs = store.get_study_user_attrs(sid)
        if PROGRESS not in attrs:
            raise ValueError(f"the Optuna study {name!r} is not a torch_pepper study (or its create was cut "
                             "off): run torch-pepper study create with its settings")
        study = cls._checked(name, store, sid, attrs, spec, lease)
        for label, given, own in (("action dim d", action_dim, study.spec.action_dim),
                                  ("steps T", steps, study.spec.steps)):
            if given is not None and given != own:
                raise ValueError(f"the study {name!r} has {label}={own}, not {given}: use its value, or another "
                                 "study for this robot")
        return study

    @classmethod
    def _checked(cls, name, store, sid, attrs, spec, lease) -> PolicyStudy:
        own = StudySpec.from_dict(attrs[SPEC])
        if spec is not None and spec != own:
            raise ValueError(f"the study {name!r} was created with other settings ({'; '.join(own.differences(spec))}"
                             " -- the study's first): open it without them, or create another study")
        return cls(name, store, sid, own, lease=lease)

    # ------------------------------------------------------------- reading
    def _lock(self) -> StorageLock:
        return StorageLock(self.storage, self.name, lease=self.lease)

    def progress(self) -> dict:
        """``{"iteration", "told": {slot: [trial id, return, rewards]}, "buffer"}`` (see :mod:`.records`)."""
        return self.storage.get_study_user_attrs(self.study_id)[PROGRESS]

    def _system_attrs(self, progress: dict) -> dict:
        key = (progress["iteration"], progress["buffer"])
        if self._attrs is None or self._attrs[0] != key:
            self._attrs = (key, self.storage.get_study_system_attrs(self.study_id))
        return self._attrs[1]

    def _state(self, progress: dict) -> dict:
        """``{"iteration", "search", "thetas" (H, d, p)}`` of the current iteration."""
        return read_blob(self._system_attrs(progress), _state_key(progress["buffer"]))

    def _rollouts(self, progress: dict) -> dict:
        """``{"iteration", "thetas" (H x d x p lists), "actions" (H x T x d lists)}`` of the
        current iteration (plain JSON: an ask needs no torch; kept for the iteration)."""
        key = (progress["iteration"], progress["buffer"])
        if self._parsed is None or self._parsed[0] != key:
            self._parsed = (key, read_blob(self._system_attrs(progress), _rollouts_key(progress["buffer"]),
                                           as_json=True))
        return self._parsed[1]

    def _write_iteration(self, iteration: int, buffer: int, state: dict, thetas) -> None:
        """The search's ``state`` (before it asked) and its rollouts ``thetas`` ``(H, d, p)``
        of ``iteration`` into ``buffer``: the torch blob for the update, JSON for the asks."""
        write_blob(self.storage, self.study_id, _state_key(buffer),
                   {"iteration": iteration, "search": state, "thetas": thetas})
        write_blob(self.storage, self.study_id, _rollouts_key(buffer),
                   {"iteration": iteration, "thetas": thetas.tolist(), "actions": self.spec.actions(thetas).tolist()},
                   as_json=True)

    def _running(self) -> list:
        from optuna.trial import TrialState

        return self.storage.get_all_trials(self.study_id, deepcopy=False, states=(TrialState.RUNNING,))

    def _trial(self, id: Any):
        """The trial of rollout ``id`` (its Optuna trial id), or a :class:`RolloutError`."""
        if isinstance(id, bool) or not isinstance(id, int):
            raise RolloutError(f"a rollout id is a whole number (the 'id' that ask gave), got {id!r}")
        try:
            trial = self.storage.get_trial(id)
            if self.storage.get_trial_id_from_study_id_trial_number(self.study_id, trial.number) != id:
                raise KeyError(id)  # another study's
            return trial
        except KeyError:
            raise RolloutError(f"the study {self.name!r} has no rollout {id}: tell the 'id' that ask gave") from None

    # ------------------------------------------------------------- ask
    def ask(self, *, timeout: float = 3600.0, wait: float | None = None, poll: float = 0.05) -> Rollout:
        """The next rollout to play: an untold slot of the current iteration that is not
        pending elsewhere (a failed or timed-out rollout's slot is handed out again, with
        its Theta).

        Args:
            timeout: seconds the robot has to tell it; after that it is handed out again.
            wait: the most seconds to wait while all ``H`` rollouts are pending (None: until
                one is free); then a :class:`TimeoutError`.
            poll: the first pause between looks (growing to 0.25 s).
        """
        start = time.monotonic()
        while True:
            with self._lock():
                progress = self._recover()
                rollout = self._hand_out(progress, timeout)
            if rollout is not None:
                return rollout
            if wait is not None and time.monotonic() - start > wait:
                raise TimeoutError(f"all {self.spec.rollouts} rollouts of iteration {progress['iteration']} of "
                                   f"{self.name!r} stayed pending for {wait:g} s: tell them, or ask again later")
            time.sleep(poll)
            poll = min(0.25, poll * 1.5)

    def _hand_out(self, progress: dict, timeout: float) -> Rollout | None:
        """A new trial for the first free slot of the iteration (failing the copies of it past
        their deadline), with its attributes in the one call that makes it; None if none is free."""
        import datetime

        from optuna.trial import FrozenTrial, TrialState

        it = progress["iteration"]
        now = time.time()
        pending = [t for t in self._open.values() if t.user_attrs[ITERATION] == it]
        busy = {t.user_attrs[SLOT] for t in pending if now <= t.user_attrs[DEADLINE]}
        free = [h for h in range(self.spec.rollouts) if str(h) not in progress["told"] and h not in busy]
        if not free:
            return None
        h = free[0]
        for t in [t for t in pending if t.user_attrs[SLOT] == h]:  # past their deadline
            self._close_failed(t, "timeout")
            del self._open[t._trial_id]
        rollouts = self._rollouts(progress)
        deadline = time.time() + float(timeout)
        attrs = {ITERATION: it, SLOT: h, THETA: rollouts["thetas"][h], DEADLINE: deadline}  # theta (d, p)
        template = FrozenTrial(number=-1, state=TrialState.RUNNING, value=None,
                               datetime_start=datetime.datetime.now(), datetime_complete=None, params={},
                               distributions={}, user_attrs=attrs, system_attrs={}, intermediate_values={},
                               trial_id=-1)
        tid = self.storage.create_new_trial(self.study_id, template_trial=template)
        return Rollout(id=tid, iteration=it, slot=h, theta=attrs[THETA], actions=rollouts["actions"][h],
                       deadline=deadline)

    # ------------------------------------------------------------- tell, fail
    def tell(self, id: int, rewards=None, *, total=None, ask_next: bool = False, timeout: float = 3600.0) -> dict:
        """Count rollout ``id``: its per-step ``rewards`` (``T`` numbers; the EM algorithms
        credit each step) or its return ``total``. Runs the iteration's update if it was the
        last of ``H``. Returns ``{"id", "iteration", "return", "updated"}``, and with
        ``ask_next`` also ``"next"``: the next rollout (as :meth:`ask` gives it, with
        ``timeout``; None while all are pending), handed out under the same lock -- a
        robot's loop in one round trip instead of two.

        Raises:
            ValueError: rewards of the wrong length, NaN or infinite (nothing is stored).
            RolloutError: an unknown id, one told (or failed) before, or one handed out
                again after its timeout.
        """
        values = checked_rewards(self.spec.steps, rewards, total)
        if "torch_pepper.search" not in sys.modules and len(self.progress()["told"]) >= self.spec.rollouts - 1:
            from .. import search  # noqa: F401  (the update's modules now, not while holding the lock: seconds)

        with self._lock():
            progress = self._recover()
            trial = self._told_trial(id, progress)
            self.storage.set_trial_user_attr(trial._trial_id, REWARDS, values)
            out, progress = self._count(trial, values, progress)
            if ask_next:
                rollout = self._hand_out(progress, timeout)
                out["next"] = None if rollout is None else rollout.to_json()
            return out

    def fail(self, id: int, reason: str, *, reward: float | None = None) -> dict:
        """Rollout ``id`` failed (the robot fell, the episode broke off). Without ``reward``
        it is an Optuna FAIL trial with ``reason``, and its slot (its Theta) is handed out
        again; with ``reward`` it counts as told with that return (a fall penalty)."""
        from optuna.trial import TrialState

        values = None if reward is None else checked_rewards(self.spec.steps, None, reward)
        with self._lock():
            progress = self._recover()
            trial = self._told_trial(id, progress)
            self.storage.set_trial_user_attr(trial._trial_id, FAIL_REASON, str(reason))
            if values is None:
                self.storage.set_trial_state_values(trial._trial_id, TrialState.FAIL)
                return {"id": id, "iteration": progress["iteration"], "return": None, "updated": False}
            self.storage.set_trial_user_attr(trial._trial_id, REWARDS, values)
            return self._count(trial, values, progress)[0]

    def _told_trial(self, id: int, progress: dict):
        """The pending trial ``id`` of the current iteration, or a :class:`RolloutError`."""
        from optuna.trial import TrialState

        if not isinstance(id, bool) and isinstance(id, int) and id in self._open:
            trial = self._open[id]
            if str(trial.user_attrs[SLOT]) in progress["told"]:  # a stray copy (a retried ask whose answer was lost)
                raise RolloutError(f"rollout {id} is a copy of slot {trial.user_attrs[SLOT]}, which was told already: "
                                   "nothing was changed; ask for a new rollout")
            return trial
        trial = self._trial(id)  # not pending in this iteration: why?
        attrs = trial.user_attrs
        if trial.state != TrialState.RUNNING or REWARDS in attrs:
            why = attrs.get(FAIL_REASON) or ("told" if REWARDS in attrs else trial.state.name.lower())
            raise RolloutError(f"rollout {id} of {self.name!r} was closed before ({why}): nothing was changed; "
                               "ask for a new rollout")
        if attrs.get(ITERATION) != progress["iteration"]:
            raise RolloutError(f"rollout {id} belongs to iteration {attrs.get(ITERATION)}, which is over: nothing "
                               "was changed; ask for a new rollout")
        return trial

    def _count(self, trial, values: list[float], progress: dict) -> tuple[dict, dict]:
        """Commit a told rollout into :data:`PROGRESS`, run the update if it completes the
        iteration, and close its trial. Returns what :meth:`tell` returns, and the new
        :data:`PROGRESS`."""
        from optuna.trial import TrialState

        ret = float(sum(values))
        slot, it = trial.user_attrs[SLOT], progress["iteration"]
        told = dict(progress["told"], **{str(slot): [trial._trial_id, ret, values]})
        progress = dict(progress, told=told)
        self.storage.set_study_user_attr(self.study_id, PROGRESS, progress)
        updated = len(told) == self.spec.rollouts
        if updated:
            progress = self._update(progress, trial._trial_id)
        self.storage.set_trial_state_values(trial._trial_id, TrialState.COMPLETE, [ret])
        self._open.pop(trial._trial_id, None)
        return {"id": trial._trial_id, "iteration": it, "return": ret, "updated": updated}, progress
