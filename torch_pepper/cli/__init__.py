"""``torch-pepper arm|nao|bukin [options]``, ``torch-pepper gym ENV_ID [options]`` and
``torch-pepper play DIR [options]`` (also ``python -m torch_pepper``).

The commands and their defaults are the task registry, :data:`torch_pepper.tasks.TASKS`
(the thesis's setups). The arguments are checked before anything heavy is imported: torch
and the task's simulator are loaded only for the run. Every mistake ends in one line on
stderr, ``torch-pepper: <what is wrong and what to do>``, with exit code 2 (1 for a failure
during the run, 130 for an interrupt), and writes nothing. ``SIGTERM`` and ``SIGHUP`` stop a
run as ``SIGINT`` does (the workers shut down, the checkpoint kept, the line that says how to
resume), with the exit code ``128 + signum`` (143, 129) that shells and schedulers read as
"terminated by that signal".
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from pathlib import Path

from ..tasks import TaskSpec
from .parser import PROG, UsageError, build_parser, prepare
from .play import PLAY, play
from .study import STUDY, study

__all__ = ["build_parser", "main"]

def _check_device(device: str) -> None:
    import torch

    try:
        torch.empty(0, device=device)
    except Exception as exc:  # RuntimeError for a bad name, AssertionError for a build without it
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"device {device!r} cannot be used ({reason}); choose one this machine has, "
                         "e.g. --device cpu") from None


def _one_line(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())


class _Terminated(KeyboardInterrupt):
    """``SIGTERM`` or ``SIGHUP`` during a run, raised where ``SIGINT`` raises ``KeyboardInterrupt``."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


#: The signals that stop a run as ``SIGINT`` does (``SIGHUP``: where the platform has it).
STOP_SIGNALS = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None)


@contextlib.contextmanager
def _signals_interrupt():
    """Within: :data:`STOP_SIGNALS` raise :class:`_Terminated` in the main thread; a repeat of
    one while the run shuts down is ignored (``SIGKILL`` still ends it). The previous handlers
    are restored after."""
    def stop(signum, frame):
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        raise _Terminated(signum)

    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield
        return
    previous = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def main(argv: list[str] | None = None) -> int:
    """Run a command; returns the exit code (0 done, 2 bad command line, 1 failed run, 130 after
    ``SIGINT``, ``128 + signum`` after ``SIGTERM`` or ``SIGHUP``)."""
    started = time.time()
    try:
        args = build_parser().parse_args(argv)
        if args.command == PLAY:
            return play(args)
        if args.command == STUDY:
            return study(args)
        args, spec, config = prepare(args)
        _check_device(config["device"])
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    except UsageError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:  # load_checkpoint's: no usable checkpoint
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    import torch
    from threadpoolctl import threadpool_limits

    from ..envs.errors import EnvSetupError
    from ..experiment.loggers import make_logger
    from ..experiment import RunConfig
    from ..experiment.storage import FolderInUseError, locked_folder

    torch.set_num_threads(args.threads)
    threadpool_limits(args.threads)  # numpy's BLAS too (pycma's eigendecompositions)
    torch.set_flush_denormal(True)  # far-off Gaussian features are float32 denormals: 8x slower matmuls
    out, resume = Path(args.out), args.resume is not None
    try:
        cfg = RunConfig(**config)  # the library's own checks, behind the command line's
    except ValueError as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    options = {o.name: getattr(args, o.name) for o in spec.options if not o.in_config}
    try:
        with _signals_interrupt(), locked_folder(out):  # the figures too: the run's last files
            run = spec.load()
            logger = make_logger(args.logger, out, spec.name)
            run(cfg, out, progress=not args.no_progress, resume=resume, logger=logger, **options)
    except FolderInUseError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except EnvSetupError as exc:  # found before the run wrote anything: a mistake of the command line
        fix = "" if exc.keyword is None else f": give --{exc.keyword.replace('_', '-')} {exc.value}"
        print(f"{PROG}: {' '.join((exc.problem + fix).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # SIGINT, or SIGTERM / SIGHUP (_Terminated)
        print(f"{PROG}: interrupted{_what_is_left(spec, out, started, resume)}", file=sys.stderr)
        return 128 + exc.signum if isinstance(exc, _Terminated) else 130
    except Exception as exc:
        print(f"{PROG}: the run failed: {_one_line(exc)}{_what_is_left(spec, out, started, resume)}",
              file=sys.stderr)
        return 1
    results = out / "results.json"
    if not results.is_file():
        print(f"{PROG}: the run ended without writing {results}", file=sys.stderr)
        return 1
    import json

    from ..plotting.curves import results_table

    print(results_table(json.loads(results.read_text())))  # what the arm's table.md holds
    print(f"results in {results}")
    return 0


def _what_is_left(spec: TaskSpec, out: Path, started: float, resume: bool) -> str:
    """``"; the results so far are in ...; continue with ..."`` for what the failed run wrote:
    the resume only of this run's checkpoint (a new run that failed before its first one left
    an earlier run's, which a resume would continue)."""
    fresh = lambda p: p.is_file() and p.stat().st_mtime >= started - 1  # noqa: E731
    text = ""
    if fresh(out / "results.json"):
        text += f"; the results so far are in {out / 'results.json'}"
    if resume or fresh(out / "checkpoint.pt"):
        text += f"; continue with: {PROG} {spec.name} --resume {out}"
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
