"""The commands of ``torch-pepper``: the thesis's experiments (``arm``, ``nao``, ``bukin``) and
any Gymnasium env (``gym ENV_ID``).

:data:`TASKS` is the registry the command line is built from: per command, its help line,
its default settings (the numbers of the thesis's setups and the documented choices where
the thesis gives none), its task-only options, and the module whose ``run`` is imported only
when the command runs. This module imports neither torch, pybullet nor matplotlib, so
``torch-pepper --help`` starts at once. Adding a task is one new :class:`TaskSpec` entry and
a module with ``run(cfg, out, *, progress=True, resume=False, logger=None, **options)``.

>>> TASKS["bukin"].defaults["variance_floor"]
1e-28
>>> sorted(TASKS)
['arm', 'bukin', 'gym', 'nao']
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import import_module
from types import MappingProxyType
from typing import Any

from ..cluster import CLUSTER_HELP, check_cluster
from ..names import COMPARISON, DEFAULT_ALGORITHM, DEFAULT_FEATURES, FEATURE_KINDS, SPACES, WEIGHTINGS

__all__ = ["CLUSTER", "TASKS", "COMMON_DEFAULTS", "TaskOption", "TaskSpec", "cluster_address", "number_above",
           "one_of", "whole_number"]


def number_above(low: float) -> Callable[[str], float]:
    """A parser of finite numbers ``> low`` (for ``argparse``'s ``type=``).

    >>> number_above(0.0)("0.5")
    0.5
    """

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > low):
            raise argparse.ArgumentTypeError(f"expected a finite number > {low:g}, got {text!r}")
        return value

    parse.__name__ = f"number above {low:g}"
    return parse


def whole_number(low: int) -> Callable[[str], int]:
    """A parser of integers ``>= low`` (for ``argparse``'s ``type=``).

    >>> whole_number(1)("3")
    3
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {low}, got {text!r}")
        return value

    parse.__name__ = f"whole number >= {low}"
    return parse


def one_of(*choices: str) -> Callable[[str], str]:
    """A parser of one of ``choices`` (for ``argparse``'s ``type=``).

    >>> one_of("a", "b")("b")
    'b'
    """

    def parse(text: str) -> str:
        if text not in choices:
            raise argparse.ArgumentTypeError(f"expected one of {', '.join(choices)}, got {text!r}")
        return text

    parse.__name__ = "one of " + ", ".join(choices)
    return parse


@dataclass(frozen=True)
class TaskOption:
    """A command-line option only one task has.

    Attributes:
        name: the key in :attr:`TaskSpec.defaults` and in the run (``--name-with-dashes``).
        parse: ``str -> value``; raises ``argparse.ArgumentTypeError`` on bad input.
        help: one line for ``--help``.
        metavar: the value's name in ``--help``.
        positional: True for an argument given without a flag (``torch-pepper gym ENV_ID``);
            it may be left out only with ``--resume``.
        in_config: True if the value changes results: it then travels in ``RunConfig.extra``
            (and so in ``results.json`` and the checkpoint's configuration); False: it is a
            keyword of the task's ``run`` (e.g. how many worker processes).
        switch: a flag without a value that turns the option on (``parse`` is then unused).
    """

    name: str
    parse: Callable[[str], Any]
    help: str
    in_config: bool
    metavar: str = "X"
    positional: bool = False
    switch: bool = False

    @property
    def flag(self) -> str:
        return self.name if self.positional else "--" + self.name.replace("_", "-")


def cluster_address(text: str) -> str:
    """A parser of ``--cluster`` (``ray``, ``auto`` or ``ray://HOST:PORT``; for ``argparse``'s ``type=``).

    >>> cluster_address("auto")
    'auto'
    """
    try:
        return check_cluster(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


#: ``--cluster``: where a task's run goes (not its configuration: a resume may move it).
CLUSTER = TaskOption("cluster", cluster_address, f"run on a Ray cluster: {CLUSTER_HELP}; the same results as the "
                     "local processes for the same split of work", in_config=False, metavar="WHERE")


@dataclass(frozen=True)
class TaskSpec:
    """One command of ``torch-pepper``.

    Attributes:
        name: the command (``"arm"``), also ``results.json``'s ``"task"``.
        help: one line for ``torch-pepper --help``.
        module: the module whose ``run`` the command calls, imported only then.
        action_dim: ``d``, the bound of ``--latent-dim`` (None: known once the env is built).
        defaults: the command's defaults of ``algos``, ``trials``, ``iterations``,
            ``rollouts``, ``elites``, ``latent_dim``, ``init_variance`` (rad^2 per parameter),
            ``variance_floor`` and of each of its :attr:`options`.
        options: its task-only options.
    """

    name: str
    help: str
    module: str
    action_dim: int | None
    defaults: Mapping[str, Any]
    options: tuple[TaskOption, ...] = ()

    def load(self) -> Callable[..., dict]:
        """The task's ``run`` (imports torch and the task's simulator)."""
        return import_module(self.module).run


#: The settings every command shares, with the same default.
COMMON_DEFAULTS = MappingProxyType({
    "seed": 0,
    "device": "cpu",
    "estep": "new-mean",
    # 1 is fastest for these small batched ops on 2 cores (numpy's BLAS too: there, with
    # 2 threads one 494 x 494 eigh of pycma took 1 s instead of 20 ms)
    "threads": 1,
    "checkpoint_every": 2.0,
    "logger": "csv",
})

DEG2 = (math.pi / 180.0) ** 2  # one deg^2 in rad^2

ARM = TaskSpec(
    name="arm",
    help="the thesis's arm experiment (Sec. 4.1, Fig. 4.1, 4.3, 4.4)",
    module="torch_pepper.tasks.arm",
    action_dim=26,
    # The thesis's setup: 26 joints, 50 rollouts, the 25 best, 200 iterations, n = 11,
    # 30 trials, all seven algorithms from the same 15 deg^2 exploration per parameter.
    defaults=MappingProxyType(dict(
        algos=",".join(COMPARISON), trials=30, iterations=200, rollouts=50, elites=25,
        latent_dim=11, init_variance=15 * DEG2, variance_floor=1e-6,
        # two processes run the algorithms side by side (pycma's CMA-ES alone is most of a
        # one-process run); the results are those of one process
        workers=2,
    )),
    options=(
        TaskOption("workers", whole_number(1), "processes running the algorithms side by side (the results "
                   "equal one process's)", in_config=False, metavar="N"),
        CLUSTER,
    ),
)

NAO = TaskSpec(
    name="nao",
    help="the thesis's NAO experiment: stand on one leg (Sec. 4.2, Fig. 4.5-4.8)",
    module="torch_pepper.tasks.nao",
    action_dim=26,
    defaults=MappingProxyType(dict(
        # The thesis's setup: PePPER (diagonal), 20 rollouts, the 5 best, 30 iterations.
        algos="pepper", trials=1, iterations=30, rollouts=20, elites=5,
        # n = 5 latent dims of the 26-dim action space. A lift needs a few coordinated
        # groups (the weight shift: both hip rolls with both ankle rolls; the left leg's
        # hip, knee and ankle pitch; the arms and head for balance), so a handful of
        # directions; with 20 rollouts and 5 elites per update, n must stay well below the
        # 25 samples that estimate W.
        latent_dim=5,
        # s0 = 0.01 rad^2 per parameter (0.1 rad = 5.7 deg standard deviation), half in W, half
        # in D: about a third of the first rollouts fall, so enough stand to learn from, and the
        # scripted lift's offsets (0.25-0.7 rad) are a few standard deviations away (the values
        # tried and what they gave: docs/design.md, "NAO").
        init_variance=0.01,
        # rad^2: a numerical floor only (EM does not collapse NAO's exploration)
        variance_floor=1e-6,
        workers=2,
    )),
    options=(
        TaskOption("workers", whole_number(0), "pybullet worker processes (0 or 1: none, in this process; with "
                   "--cluster, Ray actors)", in_config=False, metavar="N"),
        CLUSTER,
    ),
)

BUKIN = TaskSpec(
    name="bukin",
    help="the thesis's sixth Bukin function (Sec. 4.3, Fig. 4.10)",
    module="torch_pepper.tasks.bukin",
    action_dim=2,
    # The thesis's setup: 20 samples, the 5 best, 100 iterations, n = 1, 10 trials. The
    # other numbers are documented choices, measured over 10 trials, seed 0:
    defaults=MappingProxyType(dict(
        algos="pepper", trials=10, iterations=100, rollouts=20, elites=5, latent_dim=1,
        # s0 = 4 per coordinate (std 2): the start is up to ~5 away from the ridge, and
        # top-k EM shrinks the exploration geometrically, so a smaller start (s0 = 1) leaves
        # 1-3 of 10 trials stuck off the ridge (f ~ 50-150) in float64 runs of seeds 0-2,
        # while s0 = 4 puts the mean on the ridge in all of them (median f 0.10, 0.18, 0.42;
        # W aligned within 10 deg in 10/10 trials each).
        init_variance=4.0,
        # A numerical floor only (std 1e-14, a few of float64's steps at |x| = 15): on the
        # ridge f = 100 sqrt(|dy|), so the mean's f measures how far across the ridge the
        # exploration has narrowed, and any floor that binds sets it. The library's default
        # 1e-6 (std 1e-3) holds f near 3 (docs/design.md section 8 gives what other floors hold).
        variance_floor=1e-28,
        # lambda of the reward exp(-lambda f), through the library's log-space transform:
        # within the 5 elites the weights then still tell samples apart on the ridge
        # (f differences of ~1-100), without collapsing onto the single best one.
        temperature=0.01,
    )),
    options=(
        TaskOption("temperature", number_above(0.0), "lambda of the reward exp(-lambda f)", in_config=True,
                   metavar="LAMBDA"),
        CLUSTER,
    ),
)

GYM = TaskSpec(
    name="gym",
    help="any Gymnasium env (MuJoCo ones with the [gym] extra), e.g. gym InvertedPendulum-v5",
    module="torch_pepper.tasks.gym",
    action_dim=None,
    # None: derived from the env by torch_pepper.train (latent_dim ceil(d / 2), init_variance
    # from the action range, elites each algorithm's own, max_steps the env's time limit)
    defaults=MappingProxyType(dict(
        algos=DEFAULT_ALGORITHM, trials=1, iterations=100, rollouts=20, elites=None, latent_dim=None,
        init_variance=None, variance_floor=1e-6, env_id=None,
        # train's defaults (names.py)
        features=DEFAULT_FEATURES, max_steps=None, weighting="reps", temperature=None, space=None,
        eval_episodes=1, common_starts=False,
        # the rollouts in this process: a worker process builds the env from its id, and an env
        # registered only in the user's own process (gymnasium.register in a script) is unknown
        # there; --workers 2 is 1.76x on HalfCheetah's 40 rows (benchmarks/cluster.py)
        workers=1,
    )),
    options=(
        TaskOption("env_id", str, "the Gymnasium env id", in_config=True, metavar="ENV_ID", positional=True),
        TaskOption("features", one_of(*FEATURE_KINDS), f"the policy's features: {', '.join(FEATURE_KINDS)} "
                   "(time: an open-loop movement; observation: linear feedback of the normalised state)",
                   in_config=True, metavar="F"),
        TaskOption("max_steps", whole_number(1), "T, steps per episode",
                   in_config=True, metavar="T"),
        TaskOption("eval_episodes", whole_number(1), "episodes per evaluation of a mean policy (its return: their "
                   "mean)", in_config=True, metavar="N"),
        TaskOption("common_starts", bool, "common random numbers: an iteration's rollouts start from one seed, "
                   "the evaluations from fixed seeds", in_config=True, switch=True),
        TaskOption("weighting", one_of(*WEIGHTINGS), "how the EM algorithms weigh rollouts: reps (returns of "
                   "any sign) or topk (the thesis's; rewards >= 0 or --temperature)", in_config=True, metavar="W"),
        TaskOption("temperature", number_above(0.0), "lambda of the reward transform exp(lambda r) of --weighting "
                   "topk", in_config=True, metavar="LAMBDA"),
        TaskOption("space", one_of(*SPACES), "where EM fits its exploration: parameter (each "
                   "rollout's Theta; default with observation features) or action (every step's action)",
                   in_config=True, metavar="S"),
        TaskOption("workers", whole_number(1), "processes playing each iteration's rollouts, each keeping its "
                   "copies of the env (the results equal one process's; with --cluster, Ray actors, default "
                   "one per CPU)", in_config=False, metavar="N"),
        CLUSTER,
    ),
)

#: Every command, by name.
TASKS: Mapping[str, TaskSpec] = MappingProxyType({t.name: t for t in (ARM, NAO, BUKIN, GYM)})
