"""Running an experiment: a task (:class:`Task`, its :class:`EpisodeSource` and
:class:`IterationHook`), a configuration (:class:`RunConfig`), the loop of one algorithm
(:func:`run_algorithm`), a whole run with its results, checkpoints and resume
(:class:`Run`, :func:`run_task`), in one process or in a pool of workers
(:class:`~torch_pepper.pools.process.ProcessPool`), and :func:`train` for any TorchRL env.

The modules, from the bottom up: ``config`` (settings), ``task`` (what a task offers),
``results`` (statistics, merge of trial ranges), ``storage`` (atomic files, checkpoints,
the folder lock), ``loggers``, ``loop`` (one algorithm), ``pool`` (generic worker
processes), ``workers`` (algorithms as units of the pool), ``run`` (a whole run), ``train``
(a TorchRL env as a task).
"""

import importlib

#: public name -> the module that defines it, imported on first use (PEP 562): the command
#: line reads ``experiment.loggers`` without loading torch
_EXPORTS = {
    "EpisodeSource": ".task", "IterationHook": ".task", "Task": ".task", "RunConfig": ".config",
    "evaluate_mean": ".loop", "run_algorithm": ".loop", "merge_trials": ".results", "Run": ".run",
    "run_task": ".run", "train": ".train", "TrainConfig": ".train_config",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
