"""The parser of ``torch-pepper``'s task commands and the checks of a parsed command line
that need no torch (:func:`build_parser`, :func:`prepare`)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from ..experiment.loggers import LOGGERS, check_logger
from ..names import ALGORITHMS, PEERS, installed, missing_extra
from ..tasks import COMMON_DEFAULTS, TASKS, TaskSpec, number_above, whole_number
from .play import PLAY, add_play
from .study import STUDY, add_study

__all__ = ["PROG", "UsageError", "build_parser", "prepare"]

PROG = "torch-pepper"

#: The options that make up a run's configuration (``RunConfig``'s fields, the checkpoint's
#: ``config``); a resumed run takes them from its checkpoint.
CONFIG_OPTIONS = ("algos", "trials", "iterations", "rollouts", "elites", "latent_dim", "init_variance",
                  "seed", "device", "variance_floor", "estep", "checkpoint_every")
#: A task's own options that are the run's search settings (``RunConfig`` fields, not ``extra``).
SEARCH_OPTIONS = ("weighting", "temperature", "space")


#: What a default of None means, where it is not "derived from the env".
DERIVED = {"elites": "each algorithm's own: all rollouts under REPS, half otherwise",
           "temperature": "none", "space": "parameter with observation features, else action",
           "max_steps": "the env's time limit", "latent_dim": "ceil(d / 2) of the env's d action dims",
           "init_variance": "the first actions' spread is a quarter of the action range"}


class UsageError(Exception):
    """A command line that cannot run: its message becomes the one line on stderr."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse prints the usage too; one line is enough
        raise UsageError(f"{message} (see {self.prog} --help)")


def _latent_dim(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return whole_number(1)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1 or 'auto', got {text!r}") from None


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return value


class _Version(argparse.Action):
    """``--version``: the installed package's version, looked up only when asked (importlib.metadata
    takes ~0.1 s to import, a tenth of the start-up budget)."""

    def __init__(self, option_strings, dest, **kw) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help="print the version and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from importlib import metadata

        try:
            version = metadata.version("torch-pepper")
        except metadata.PackageNotFoundError:  # a source tree on PYTHONPATH, not installed
            version = "unknown (not installed)"
        print(f"{PROG} {version}")
        parser.exit()


def _shown(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _add_task(sub, spec: TaskSpec) -> None:
    d = {**COMMON_DEFAULTS, **spec.defaults}
    p = sub.add_parser(spec.name, help=spec.help, description=spec.help + ".")

    def add(flag: str, help: str, **kw) -> None:
        key = flag[2:].replace("-", "_")
        shown = ""
        if key in d:  # None: the task derives the value (torch_pepper.train, from the env)
            value = _shown(d[key]) if d[key] is not None else DERIVED.get(key, "from the env")
            shown = f" (default: {value})"
        p.add_argument(flag, default=None, help=help + shown, **kw)

    # every option defaults to None, so that main() knows which were given (see --resume)
    add("--algos", f"comma-separated algorithms, from: {', '.join(ALGORITHMS)}; or all, or peers "
        f"({', '.join(PEERS)})", metavar="A,B")
    add("--trials", "independent trials, batched", type=whole_number(1), metavar="N")
    add("--iterations", "updates per trial", type=whole_number(1), metavar="N")
    add("--rollouts", "H, rollouts per iteration", type=whole_number(1), metavar="H")
    add("--elites", "k, best rollouts used per update (at most H)", type=whole_number(1), metavar="K")
    add("--latent-dim", f"n, PePPER's latent dims (1 to {spec.action_dim or 'd'}), or 'auto' (pruned and grown while "
        "learning)", type=_latent_dim, metavar="N")
    add("--init-variance", "s0, initial exploration variance per parameter (rad^2)", type=number_above(0.0), metavar="S0")
    add("--variance-floor", "lower bound of every exploration variance after an update (> 0)",
        type=number_above(0.0), metavar="V")
    add("--estep", "PePPER's E-step with the new mean or the thesis's literal order",
        choices=["new-mean", "old-mean"])
    add("--seed", "seed of every random draw", type=whole_number(0), metavar="N")
    add("--device", "torch device of the searches and the env", metavar="DEV")
    add("--threads", "torch and BLAS threads", type=whole_number(1), metavar="N")
    where = "/".join(["runs", spec.name] + [o.metavar for o in spec.options if o.positional])
    add("--out", f"output folder (default: {where})", type=Path, metavar="DIR")
    add("--resume", "continue the run in this folder, with its own settings", type=Path, metavar="DIR")
    add("--checkpoint-every", "least seconds between checkpoints, at least 10x the time one takes "
        "(0: after every iteration)", type=_seconds, metavar="S")
    add("--logger", "torchrl logger for the per-iteration metrics (written under the output folder)",
        choices=LOGGERS)

    for option in spec.options:
        if option.positional:  # optional only for --resume: checked in _prepare
            p.add_argument(option.name, nargs="?", default=None, type=option.parse, metavar=option.metavar,
                           help=option.help)
        elif option.switch:
            add(option.flag, option.help, action="store_true")
        else:
            add(option.flag, option.help, type=option.parse, metavar=option.metavar)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command in :data:`~torch_pepper.tasks.TASKS`."""
    parser = _Parser(prog=PROG, description="PePPER policy search (K. S. Luck 2014) with PoWER and CMA-ES "
                     "baselines on the thesis's experiments.")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join([*TASKS, PLAY, STUDY]) + "}")
    for spec in TASKS.values():
        _add_task(sub, spec)
    add_play(sub)
    add_study(sub)
    return parser


def _check_algos(text: str) -> list[str]:
    # "all" and "peers": those installed here (snes and pgpe need the [peers] extra)
    groups = {"all": installed(ALGORITHMS), "peers": installed(PEERS)}
    if text.strip() in groups:
        return groups[text.strip()]
    algos = [a.strip() for a in text.split(",") if a.strip()]
    if not algos:
        raise UsageError(f"--algos {text!r} names no algorithm; give one or more of {','.join(ALGORITHMS)}")
    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        raise UsageError(f"unknown algorithm(s) {','.join(unknown)} in --algos; choose from {','.join(ALGORITHMS)}")
    twice = sorted({a for a in algos if algos.count(a) > 1})
    if twice:
        raise UsageError(f"--algos names {','.join(twice)} more than once; name each algorithm once")
    missing = missing_extra(algos)
    if missing:
        raise UsageError(missing)
    return algos


def _check_writable(folder: Path, flag: str) -> None:
    """``folder`` is, or can be made, a folder this process can write in."""
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"{flag} {folder} is a file, not a folder; choose a folder")
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{flag} {folder} lies under the file {existing}; choose a folder path")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {folder}: no permission to write in {existing}; choose a folder you can write to")


def _resumed_config(args, spec: TaskSpec, given: set[str]) -> dict:
    """The checkpoint's configuration, after refusing another task's run and options that differ."""
    from ..experiment.storage import load_checkpoint

    state = load_checkpoint(args.resume)
    task = state.get("task") or state.get("results", {}).get("task")
    if task is not None and task != spec.name:
        raise UsageError(f"{args.resume} holds a run of the {task} task, not of {spec.name}; resume it with "
                         f"{PROG} {task} --resume {args.resume}")
    config = state["config"]
    run_values = dict(config, **config.get("extra", {}))
    differ = []
    for key in sorted(given & set(run_values)):
        value = getattr(args, key)
        if key == "algos":
            value = _check_algos(value)
            run_value = list(run_values[key])
        else:
            run_value = run_values[key]
        if value != run_value:
            differ.append(f"--{key.replace('_', '-')} {_shown(value)} (the run's: {_shown(run_value)})")
    if differ:
        raise UsageError(f"{', '.join(differ)} differ from the run in {args.resume}; resume without them, "
                         "or start a new run with them in another --out")
    return config


def prepare(args):
    """Check everything of a task's parsed command line that needs no torch; returns (args, spec, config)."""
    spec = TASKS[args.command]
    given = {k for k, v in vars(args).items() if v is not None and k not in ("command", "no_progress")}
    for key, value in {**COMMON_DEFAULTS, **spec.defaults}.items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    try:
        check_logger(args.logger)
    except ModuleNotFoundError as exc:
        raise UsageError(str(exc)) from None
    if args.resume is not None:
        if "out" in given and Path(args.out).resolve() != Path(args.resume).resolve():
            raise UsageError(f"--out {args.out} and --resume {args.resume} differ; a resumed run writes into "
                             "its own folder: drop --out")
        args.out = args.resume
        config = _resumed_config(args, spec, given)
    else:
        for option in spec.options:
            if option.positional and getattr(args, option.name) is None:
                raise UsageError(f"{spec.name} needs {option.metavar}, {option.help} (e.g. {PROG} {spec.name} "
                                 f"InvertedPendulum-v5), or --resume DIR")
        algos = _check_algos(args.algos)
        if spec.action_dim is not None and args.latent_dim not in ("auto", None) and args.latent_dim > spec.action_dim:
            raise UsageError(f"--latent-dim {args.latent_dim} exceeds the {spec.name} task's {spec.action_dim} "
                             f"action dims; give 1 to {spec.action_dim} or 'auto'")
        # a command with an argument (the env id) gets a folder per value
        named = [getattr(args, o.name) for o in spec.options if o.positional]
        args.out = args.out if args.out is not None else Path("runs", spec.name, *named)
        config = {key: getattr(args, key) for key in CONFIG_OPTIONS}
        config["algos"] = algos
        extra = {o.name: getattr(args, o.name) for o in spec.options if o.in_config}
        # the algorithms' options among them are the run's own settings (RunConfig.search_options)
        config.update({k: extra.pop(k) for k in SEARCH_OPTIONS if k in extra})
        config["extra"] = extra
    _check_writable(Path(args.out), "--resume" if args.resume is not None else "--out")
    return args, spec, config
