"""``torch-pepper study create|ask|tell|fail|status|plot|export|serve NAME --storage URL``: a
policy search as an Optuna study, for robot controllers in any language (JSON on stdin and
stdout, or files). See :mod:`torch_pepper.study` and docs/study.md.

Exit codes: 0 done; 2 a bad command or bad input (one line on stderr, nothing stored); 3
``ask`` found no rollout free within ``--wait`` (all ``H`` pending elsewhere: ask again).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["STUDY", "add_study", "study"]

STUDY = "study"
PROG = "torch-pepper study"

#: ``create``'s flags -> :class:`~torch_pepper.study.StudySpec` fields (the rest by ``--spec FILE``).
SPEC_FLAGS = ("action_dim", "steps", "bases", "algo", "rollouts", "elites", "init_variance", "low", "high", "seed",
              "latent_dim", "feature_variance", "feature_spacing")


def _numbers(text: str):
    """``--low``/``--high``: one number, or comma-separated numbers (one per action dim)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or comma-separated numbers, got {text!r}") from None
    return values[0] if len(values) == 1 else values


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", metavar="NAME", help="the study (an Optuna study name)")
    p.add_argument("--storage", metavar="URL", help="Optuna storage: sqlite:///FILE (default sqlite:///NAME.db), "
                   "postgresql://..., mysql+pymysql://..., or grpc://HOST:PORT (Optuna's gRPC proxy)")
    p.add_argument("--retry", type=float, default=60.0, metavar="S",
                   help="seconds to keep retrying a storage that is away (default: 60)")


def _add_create(sub) -> None:
    p = sub.add_parser("create", help="make a study (or open it, if it exists with the same settings)")
    _common(p)
    p.add_argument("--action-dim", type=int, metavar="D", help="d, the action (joint) dims")
    p.add_argument("--steps", type=int, metavar="T", help="T, the steps of an episode")
    p.add_argument("--bases", type=int, metavar="P", help="p Gaussian time features (default: ceil(T/3)+1)")
    p.add_argument("--algo", metavar="A", help="the algorithm (default: pepper-adaptive)")
    p.add_argument("--rollouts", type=int, metavar="H", help="H rollouts an iteration (default: 20)")
    p.add_argument("--elites", type=int, metavar="K", help="k best rollouts an update uses (default: the algorithm's)")
    p.add_argument("--init-variance", type=float, metavar="S0", help="s0 per parameter (default: 0.01 rad^2)")
    p.add_argument("--low", type=_numbers, metavar="L", help="lower action bound(s): L or L1,...,Ld")
    p.add_argument("--high", type=_numbers, metavar="U", help="upper action bound(s): U or U1,...,Ud")
    p.add_argument("--seed", type=int, metavar="S", help="seed of the search (default: 0)")
    p.add_argument("--latent-dim", metavar="N", help="PePPER's n, or auto (default: ceil(d/2))")
    p.add_argument("--feature-variance", type=float, metavar="V", help="of the time features (default: 3 steps^2)")
    p.add_argument("--feature-spacing", type=float, metavar="S", help="of the time features (default: 3 steps)")
    p.add_argument("--spec", type=Path, metavar="FILE", help="JSON of further settings (features, mean0, "
                   "temperature, variance_floor, credit, dtype, ...); the flags above win")


def add_study(sub) -> None:
    """Add ``study`` and its commands to the ``torch-pepper`` subparsers ``sub``."""
    top = sub.add_parser(STUDY, help="a policy search as an Optuna study that robots drive by ask and tell",
                         description="A policy search as an Optuna study that robots drive: ask for a rollout, "
                         "play it, tell its rewards; JSON on stdin/stdout (see docs/study.md).")
    cmds = top.add_subparsers(dest="study_command", required=True, metavar="{create,ask,tell,fail,status,plot,"
                              "export,serve}")
    _add_create(cmds)
    p = cmds.add_parser("ask", help="the next rollout: {id, theta, actions} as JSON")
    _common(p)
    p.add_argument("--timeout", type=float, default=3600.0, metavar="S",
                   help="seconds to tell it before it is handed out again (default: 3600)")
    p.add_argument("--wait", type=float, default=3600.0, metavar="S",
                   help="seconds to wait while every rollout is pending (default: 3600; then exit 3)")
    p.add_argument("--action-dim", type=int, metavar="D", help="refuse a study whose d differs")
    p.add_argument("--steps", type=int, metavar="T", help="refuse a study whose T differs")
    p.add_argument("--out", type=Path, metavar="FILE", help="write the JSON here instead of stdout")
    p = cmds.add_parser("tell", help='count a rollout: {"id", "rewards": [T]} or {"id", "return": R} on stdin')
    _common(p)
    p.add_argument("--in", dest="input", type=Path, metavar="FILE", help="read the JSON from FILE, not stdin")
    p.add_argument("--ask", action="store_true", help="also hand out the next rollout, as \"next\" (null while all "
                   "are pending): one call a rollout")
    p.add_argument("--timeout", type=float, default=3600.0, metavar="S", help="with --ask: as ask's --timeout")
    p = cmds.add_parser("fail", help="a rollout failed: handed out again, or counted with --reward R")
    _common(p)
    p.add_argument("--id", type=int, metavar="ID", help="the rollout (else JSON {\"id\", \"reason\"} on stdin)")
    p.add_argument("--reason", default="failed", help="why (kept with the Optuna trial)")
    p.add_argument("--reward", type=float, metavar="R", help="count it with this return (a fall penalty)")
    p = cmds.add_parser("status", help="iteration, told and pending rollouts, returns so far")
    _common(p)
    p.add_argument("--json", action="store_true", help="as JSON")
    p = cmds.add_parser("plot", help="the learning curve as a PNG")
    _common(p)
    p.add_argument("--out", type=Path, metavar="PNG", help="default: NAME.png")
    p = cmds.add_parser("export", help="results.json (and policies.pt) as the other commands write them")
    _common(p)
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p = cmds.add_parser("serve", help="Optuna's gRPC proxy of --storage, for robots on other machines")
    _common(p)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)")
    p.add_argument("--port", type=int, default=13000, help="port (default: 13000)")


def _spec(args):
    from ..study import StudySpec

    settings = {}
    if args.spec is not None:
        try:
            settings = json.loads(args.spec.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--spec {args.spec}: cannot read JSON settings ({exc})") from None
        if not isinstance(settings, dict):
            raise ValueError(f"--spec {args.spec} must hold a JSON object of settings")
    for key in SPEC_FLAGS:
        value = getattr(args, key)
        if value is not None:
            settings[key] = int(value) if key == "latent_dim" and str(value).isdigit() else value
    for key, flag in (("action_dim", "--action-dim"), ("steps", "--steps")):
        if key not in settings:
            raise ValueError(f"create needs {flag} (or {key!r} in --spec)")
    return StudySpec.from_dict(settings)


def _read_json(path: Path | None) -> dict:
    text = sys.stdin.read() if path is None else Path(path).read_text()
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"the input is not JSON ({exc}): give e.g. {{\"id\": 3, \"rewards\": [...]}}") from None
    if not isinstance(obj, dict) or "id" not in obj:
        raise ValueError("the input must be a JSON object with 'id' (and 'rewards' or 'return')")
    return obj


def _emit(obj, path: Path | None = None) -> None:
    text = json.dumps(obj)
    if path is None:
        print(text, flush=True)
    else:
        from ..experiment.storage import atomic_write_json

        atomic_write_json(path, obj)


def _run(args) -> int:
    from ..study import PolicyStudy, report

    cmd, url = args.study_command, args.storage
    if cmd == "create":
        study = PolicyStudy.create(args.name, _spec(args), url, retry=args.retry)
        _emit({"study": study.name, "iteration": study.progress()["iteration"], "spec": study.spec.to_dict()})
        return 0
    if cmd == "serve":
        return _serve(args)
    study = PolicyStudy.open(args.name, url, retry=args.retry, action_dim=getattr(args, "action_dim", None),
                             steps=getattr(args, "steps", None))
    if cmd == "ask":
        try:
            rollout = study.ask(timeout=args.timeout, wait=args.wait)
        except TimeoutError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            return 3
        _emit(rollout.to_json(), args.out)
    elif cmd == "tell":
        obj = _read_json(args.input)
        _emit(study.tell(obj["id"], obj.get("rewards"), total=obj.get("return"), ask_next=args.ask,
                         timeout=args.timeout))
    elif cmd == "fail":
        obj = {"id": args.id, "reason": args.reason, "reward": args.reward} if args.id is not None else \
            _read_json(None)
        _emit(study.fail(obj["id"], obj.get("reason", "failed"), reward=obj.get("reward")))
    elif cmd == "status":
        s = report.status(study)
        if args.json:
            _emit(s)
        else:
            last = f"{s['return_mean'][-1]:.4g}" if s["return_mean"] else "none yet"
            print(f"{s['study']} ({s['algo']}): iteration {s['iteration']}, {s['told']} of {s['rollouts']} told, "
                  f"{s['pending']} pending, {s['failed']} failed; mean return of the latest iteration {last}, "
                  f"best {s['best']}")
    elif cmd == "plot":
        _emit({"plot": str(report.plot(study, args.out or Path(f"{args.name}.png")))})
    elif cmd == "export":
        report.export(study, args.out)
        _emit({"results": str(args.out / "results.json")})
    return 0


def _serve(args) -> int:
    from optuna.storages import run_grpc_proxy_server

    from ..study.connect import connect, default_url

    storage = connect(args.storage or default_url(args.name), retry=args.retry)
    print(f"{PROG}: serving {args.storage or default_url(args.name)} on grpc://{args.host}:{args.port}",
          file=sys.stderr, flush=True)
    run_grpc_proxy_server(storage._storage, host=args.host, port=args.port)
    return 0


def study(args) -> int:
    """Run a parsed ``torch-pepper study`` command; returns the exit code."""
    try:
        return _run(args)
    except (ValueError, ConnectionError, TimeoutError, ModuleNotFoundError, OSError) as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted (nothing told is lost)", file=sys.stderr)
        return 130
