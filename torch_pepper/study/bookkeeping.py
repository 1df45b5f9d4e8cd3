"""The bookkeeping behind :class:`~.core.PolicyStudy`: putting right what a killed process
left (:meth:`Bookkeeping._recover`) and the iteration's update (:meth:`Bookkeeping._update`),
each run by a process that holds the study's lock."""

from __future__ import annotations

from .records import (
    FAIL_REASON,
    ITERATION,
    MEAN,
    PROGRESS,
    REWARDS,
    SLOT,
    UPDATED_TO,
)

__all__ = ["Bookkeeping"]


class Bookkeeping:
    """What :class:`~.core.PolicyStudy` does under its lock besides handing out and counting."""

    def _recover(self) -> dict:
        """Put right what a killed process left, from the pending trials alone: a told
        rollout not yet counted is counted, one counted but not closed is closed, a stray
        copy fails (``"superseded"``), and an iteration with all ``H`` told but not updated
        is updated. Keeps the pending rollouts in ``_open`` (one past its deadline can still
        be told until :meth:`_hand_out` hands its slot out again and fails it, ``"timeout"``).
        Returns :data:`PROGRESS`."""
        from optuna.trial import TrialState

        progress = self.progress()
        it, told = progress["iteration"], dict(progress["told"])
        to_close, last = [], None
        self._open = {}  # trial id -> trial: the rollouts pending now (untold, this iteration)
        for t in self._running():
            a = t.user_attrs
            if ITERATION not in a:  # not a rollout of this study's
                continue
            if REWARDS not in a and a[ITERATION] == it:  # pending (past its deadline: until handed out again)
                self._open[t._trial_id] = t
                continue
            slot = str(a[SLOT])
            if REWARDS in a and a[ITERATION] == it and slot not in told:
                told[slot] = [t._trial_id, float(sum(a[REWARDS])), a[REWARDS]]
            if REWARDS in a and (a[ITERATION] < it or told[slot][0] == t._trial_id):
                to_close.append(t)
                last = t._trial_id if a[ITERATION] == it else last
                continue
            self._close_failed(t, "superseded")  # a copy of a slot told by another, or of an updated iteration
        if told != progress["told"]:
            progress = dict(progress, told=told)
            self.storage.set_study_user_attr(self.study_id, PROGRESS, progress)
        if len(told) == self.spec.rollouts:
            progress = self._update(progress, last)
        for t in to_close:
            self.storage.set_trial_state_values(t._trial_id, TrialState.COMPLETE, [float(sum(t.user_attrs[REWARDS]))])
        return progress

    def _close_failed(self, trial, reason: str) -> None:
        from optuna.trial import TrialState

        self.storage.set_trial_user_attr(trial._trial_id, FAIL_REASON, reason)
        self.storage.set_trial_state_values(trial._trial_id, TrialState.FAIL)

    def _update(self, progress: dict, trial_id: int) -> dict:
        """The iteration's update, from its ``H`` told rollouts in slot order; writes the new
        state and the next rollouts into the other buffer, the mean into trial ``trial_id``
        (still pending), then commits :data:`PROGRESS` (the next iteration), which it returns."""
        import copy

        import torch

        it, state = progress["iteration"], self._state(progress)
        search = self.spec.build_search()
        search.load_state_dict(copy.deepcopy(state["search"]))
        theta = search.ask()[0]  # (H, d, p): the search's pending rollouts, as handed out
        if not torch.equal(theta, state["thetas"]):
            raise RuntimeError(f"the {self.spec.algo} search re-asked other rollouts from its stored state than it "
                               "handed out: its state_dict does not hold all its random state")
        rows = [progress["told"][str(h)][2] for h in range(self.spec.rollouts)]  # (H, T) rewards
        search.tell(self.spec.rollout_data(theta, torch.tensor(rows, dtype=torch.float64)))  # (H, T) rewards
        after = copy.deepcopy(search.state_dict())
        mean = search.mean[0].tolist()  # (d, p)
        buffer = 1 - progress["buffer"]
        self._write_iteration(it + 1, buffer, after, search.ask()[0])
        self.storage.set_trial_user_attr(trial_id, MEAN, mean)
        self.storage.set_trial_user_attr(trial_id, UPDATED_TO, it + 1)
        progress = {"iteration": it + 1, "told": {}, "buffer": buffer}
        self.storage.set_study_user_attr(self.study_id, PROGRESS, progress)
        self.updates.append(it)
        return progress
