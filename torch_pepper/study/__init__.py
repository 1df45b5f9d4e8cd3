"""Policy search driven by robots through an Optuna study (the ``[study]`` extra).

Every algorithm of :data:`torch_pepper.search.REGISTRY` drives an Optuna study: one Optuna
trial is one rollout (its Theta, trajectory and rewards kept as trial attributes, not as
Optuna parameters), the search's state and the iteration live in the storage, so any
process -- on this machine through SQLite, on others through an RDB server or Optuna's gRPC
proxy -- continues the study::

    study = PolicyStudy.create("nao", StudySpec(action_dim=26, steps=5, bases=2))
    r = study.ask()                       # r.id, r.theta (d x p), r.actions (T x d)
    study.tell(r.id, rewards)             # T per-step rewards; the update after H of them

``torch-pepper study create|ask|tell|fail|status|plot|export|serve`` is the same for
controllers in any language (JSON on stdin/stdout). See docs/study.md.
"""

from .connect import StorageUnreachable, connect
from .core import PolicyStudy, RolloutError
from .lock import LockTimeout, StorageLock
from .records import Rollout
from .spec import StudySpec

__all__ = ["LockTimeout", "PolicyStudy", "Rollout", "RolloutError", "StorageLock", "StorageUnreachable",
           "StudySpec", "connect"]
