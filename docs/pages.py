#!/usr/bin/env python
"""The numbers of README.md and docs/*.md, written from the result files in docs/results/.

Every table (or single value) a result file backs sits between markers::

    <!-- table: NAME -->            <!-- value: NAME -->31.50<!-- /value -->
    | ... |
    <!-- /table -->

and this script rewrites what lies between them from ``docs/results/*.json``::

    python docs/pages.py            # rewrite the marked tables in place
    python docs/pages.py --check    # exit 1 (naming each) where a page differs from the files
    python docs/pages.py extract RUN/results.json docs/results/NAME.json \\
        --command "python -m torch_pepper arm ..." --commit 8fdcb45 [--checkpoints 1,10,19,50,100,200]
    python docs/pages.py curves OUT.png RUN1/results.json[=LABEL] RUN2/results.json ...

``curves`` draws the learning curves of several runs of one task in one figure (with
``torch_pepper.plotting.plot_curves``; LABEL renames a run's one algorithm). ``extract`` keeps of a run's ``results.json`` what the tables show: its config, and per
algorithm each curve at the checkpoints, the final per-trial values and the seconds; a few
files hold a table derived from runs instead (``header`` and ``rows``). A
result file records the command that made it and the commit it ran at; files marked
``"recorded"`` hold numbers of earlier runs whose ``results.json`` was not kept, copied from
the page they first appeared on, and the page says so next to them.
Standard library only.
"""
from __future__ import annotations

import argparse
import json
import re
import os
import statistics
import subprocess
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
RESULTS = DOCS / "results"
PAGES = ["README.md", "docs/experiments.md", "docs/peers.md", "docs/own-env.md", "docs/cli.md"]
COMMANDS = ("main", "arm", "nao", "bukin", "gym", "play")
ARM_CHECKPOINTS = (1, 10, 19, 50, 100, 200)
THESIS = ["pepper", "pepper-isotropic", "power-static", "power-diagonal", "power-full", "power-joint", "cmaes"]

BLOCK = re.compile(r"(<!-- table: (?P<name>[\w.-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)
HELP = re.compile(r"(<!-- help: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /help -->)", re.S)
VALUE = re.compile(r"(<!-- value: (?P<name>[\w.-]+) -->)(?P<body>.*?)(<!-- /value -->)", re.S)


def _strict(value):
    raise ValueError(f"not strict JSON: {value}")


def load(name: str) -> dict:
    """A result file, parsed as strict JSON (no NaN or Infinity)."""
    with open(RESULTS / f"{name}.json") as f:
        return json.load(f, parse_constant=_strict)


# ---------------------------------------------------------------- extract


def extract(src: Path, dst: Path, command: str, commit: str, checkpoints=None, note: str | None = None) -> dict:
    """The compact result file of one run's results.json: what the tables show."""
    full = json.loads(Path(src).read_text())
    out = {"command": command, "commit": commit, "task": full.get("task"), "config": full["config"]}
    if note:
        out["note"] = note
    algos = {}
    for name, e in full["algorithms"].items():
        n = len(e["return_mean"])
        its = [i for i in (checkpoints or range(n)) if i < n]
        entry = {"checkpoints": its}
        for key, curve in e.items():
            if key.endswith(("_mean", "_std")) and isinstance(curve, list):
                entry[key] = [round(curve[i], 6) for i in its]
        entry["final"] = {k: [round(x, 6) for x in v] for k, v in e.get("final", {}).items()}
        if "successes" in e:
            entry["successes"] = e["successes"]
        entry["seconds"] = round(e["seconds"], 1)
        algos[name] = entry
    out["algorithms"] = algos
    dst.write_text(json.dumps(out, indent=1, allow_nan=False) + "\n")
    return out


# ---------------------------------------------------------------- renderers


def _at(entry: dict, key: str, iteration: int) -> float:
    return entry[key][entry["checkpoints"].index(iteration)]


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _curve_table(name: str, algos=None, seconds: bool = False) -> str:
    r = load(name)["algorithms"]
    header = ["algorithm"] + [f"it. {i}" for i in ARM_CHECKPOINTS] + (["seconds"] if seconds else [])
    rows = []
    for a in algos or r:
        e = r[a]
        cells = [f"{_at(e, 'return_mean', i):.2f} +- {_at(e, 'return_std', i):.2f}" for i in ARM_CHECKPOINTS]
        rows.append([a] + cells + ([f"{e['seconds']:.0f}"] if seconds else []))
    return _table(header, rows)


ARM_RUNS = {"5": "arm_all_5", "15": "arm_all", "60": "arm_all_60"}
"""The every-algorithm arm run (30 trials, 200 iterations) from s0 = 5, 15 and 60 deg^2."""


def _variance_mean(algo: str, s0: str, iteration: int) -> float:
    """The arm's mean return of ``algo`` at ``iteration`` from s0 = 5, 15 or 60 deg^2."""
    return _at(load(ARM_RUNS[s0])["algorithms"][algo], "return_mean", iteration)


def t_arm_variances() -> str:
    algos = list(load("arm_all")["algorithms"])
    algos.remove("pepper-adaptive")
    algos.insert(0, "pepper-adaptive")
    its = (19, 50, 100, 200)
    vals = {(a, s, i): round(_variance_mean(a, s, i), 1) for a in algos for s in ("5", "15", "60") for i in its}
    best = {(s, i): max(vals[a, s, i] for a in algos) for s in ("5", "15", "60") for i in its}
    rows = []
    for a in algos:
        cells = [" / ".join((f"**{vals[a, s, i]:.1f}**" if vals[a, s, i] == best[s, i] else f"{vals[a, s, i]:.1f}")
                            for i in its) for s in ("5", "15", "60")]
        rows.append([a] + cells)
    return _table(["algorithm"] + [f"{s} deg^2: 19 / 50 / 100 / 200" for s in ("5", "15", "60")], rows)


def t_arm_adaptive() -> str:
    rows = []
    for s0 in ("5", "15", "60"):
        for a in ["pepper-adaptive"] + [x for x in THESIS if x != "pepper-isotropic"]:
            vals = [_variance_mean(a, s0, i) for i in (19, 50, 100, 200)]
            rows.append([s0, f"**{a}**" if a == "pepper-adaptive" else a] + [f"{v:.2f}" for v in vals])
    return _table(["s0 (deg^2)", "algorithm", "it. 19", "it. 50", "it. 100", "it. 200"], rows)


def _stored(name: str, key: str | None = None) -> str:
    """A table kept as ``header`` and ``rows`` in a result file (or in its part ``key``)."""
    r = load(name) if key is None else load(name)[key]
    return _table(r["header"], r["rows"])


def _bukin_row(a: str, e: dict) -> list[str]:
    f = e["final"]["f"]
    return [a, f"{statistics.median(f):.3g}", f"{statistics.median(e['final']['distance']):.3g}",
            f"{sum(x < 1 for x in f)} of {len(f)}"]


def t_bukin() -> str:
    r = load("bukin")["algorithms"]
    return _table(["algorithm", "median f(mean)", "median distance to (-10, 1)", "trials with f < 1"],
                  [_bukin_row(a, e) for a, e in r.items()])


IP_ALGOS = [("pepper", "ip_pepper"), ("pepper-adaptive", "ip_pepper-adaptive"),
            ("pepper --weighting topk", "ip_pepper-topk"), ("cmaes", "ip_cmaes"), ("sep-cmaes", "ip_sep-cmaes"),
            ("pibb", "ip_pibb"), ("ars", "ip_ars"), ("snes", "ip_snes"), ("pgpe", "ip_pgpe"), ("pi2", "ip_pi2")]


def _ip_cell(e: dict) -> str:
    fin = e["final"]["return"]
    solved = sum(x >= 1000 for x in fin)
    first = _first_at(e, 1000)
    tail = f"all from iteration {first} on" if first is not None and solved == len(fin) else \
        f"mean {statistics.fmean(fin):.0f}"
    return f"{solved} of {len(fin)} ({tail})"


def t_ip() -> str:
    rows = []
    for label, name in IP_ALGOS:
        r = load(name)
        e = next(iter(r["algorithms"].values()))
        rows.append([f"`{label}`", _ip_cell(e), f"{e['seconds'] / 60:.1f} min", f"at {r['commit']}"])
    return _table(["algorithm", "trials at 1000 after 20 iterations", "wall time", "measured"], rows)


def _first_at(e: dict, level: float) -> int | None:
    """The first iteration whose mean return is at least ``level`` (None: never)."""
    return next((i for i, m in zip(e["checkpoints"], e["return_mean"]) if m >= level), None)


def _gym_runs(prefix: str, algos: list[str], summary) -> str:
    """One row per run ``docs/results/<prefix>_<algo>.json``: its ``summary(entry, rollouts)``
    and its wall time."""
    rows = []
    for a in algos:
        r = load(f"{prefix}_{a}")
        e = r["algorithms"][a]
        rows.append([f"`{a}`", summary(e, r["config"]["rollouts"]), f"{e['seconds'] / 60:.1f} min"])
    return _table(["algorithm", "result", "wall time"], rows)


def _reacher(e: dict, rollouts: int) -> str:
    best = max(range(len(e["return_mean"])), key=e["return_mean"].__getitem__)
    fin = e["final"]["return"]
    return (f"best {e['return_mean'][best]:.1f} (iteration {e['checkpoints'][best]}), final "
            f"{statistics.fmean(fin):.1f} +- {statistics.stdev(fin):.1f}; the initial mean policy gives "
            f"{e['return_mean'][0]:.1f}")


def _halfcheetah(e: dict, rollouts: int) -> str:
    reached = []
    for level in (1000, 3000):
        i = _first_at(e, level)
        reached.append(f"{level} after {i * rollouts} episodes" if i is not None else f"never {level}")
    fin = e["final"]["return"]
    return (f"{', '.join(reached)}; final {statistics.fmean(fin):.0f} +- {statistics.stdev(fin):.0f} "
            f"({', '.join(f'{x:.0f}' for x in fin)}), last 10 iterations {statistics.fmean(e['return_mean'][-10:]):.0f}")


def _swimmer(e: dict, rollouts: int) -> str:
    fin = e["final"]["return"]
    return (f"{_at(e, 'return_mean', 5):.0f} after 5 iterations, {statistics.fmean(fin):.0f} +- "
            f"{statistics.stdev(fin):.0f} after {e['checkpoints'][-1]} ({sum(x >= 325 for x in fin)} of {len(fin)} "
            f"trials at 325 or more)")


REACHER = ["pepper-adaptive", "pepper", "cmaes", "ars"]
HALFCHEETAH = ["pepper-adaptive", "pepper", "cmaes"]
SWIMMER = ["pepper-adaptive", "sep-cmaes", "cmaes", "ars"]


def t_nao_adaptive() -> str:
    rows = []
    for seed in (0, 1):
        e = load(f"nao_adaptive_s{seed}")["algorithms"]["pepper-adaptive"]
        s = e["successes"]
        rows.append([str(seed), " / ".join(str(s[str(i)]) for i in range(1, 6)),
                     f"{round(e['fallen_mean'][5] * len(e['final']['return']))}", f"{e['seconds']:.0f}"])
    return _table(["seed", "successes after 1 / 2 / 3 / 4 / 5", "mean policies fallen at 5", "seconds"], rows)


NAO_THIRTY_ITS = (1, 2, 3, 4, 5, 10, 15, 20, 25, 30)


def _nao_thirty_row(algo: str, seed: int, e: dict) -> list[str]:
    n = len(e["final"]["success"])
    counts = [str(round(_at(e, "success_mean", i) * n)) for i in NAO_THIRTY_ITS]
    counts[-1] = f"**{counts[-1]}**"
    fallen = [f for i, f in zip(e["checkpoints"], e["fallen_mean"]) if i >= 1]
    heights = [100 * h for h, ok in zip(e["final"]["left_foot_height"], e["final"]["success"]) if ok]
    span = f"{min(heights):.1f}-{max(heights):.1f}" if heights else "-"
    return [algo, str(seed), " / ".join(counts), f"{sum(f > 0 for f in fallen)} ({round(max(fallen) * n)})", span]


def t_nao_thirty() -> str:
    """The 30-iteration NAO runs: from their result files where kept (``nao_thirty_sS.json``),
    the others as recorded."""
    recorded = load("nao_earlier")["thirty"]
    rows = []
    for algo in ("pepper-adaptive", "pepper"):
        for seed in (0, 1):
            kept = RESULTS / f"nao_thirty_s{seed}.json"
            r = load(kept.stem) if kept.exists() else {"algorithms": {}}
            if algo in r["algorithms"]:
                rows.append(_nao_thirty_row(algo, seed, r["algorithms"][algo]) + [f"at {r['commit']}"])
            else:
                old = next(row for row in recorded["rows"] if row[:2] == [algo, str(seed)])
                rows.append(old + ["recorded"])
    return _table(recorded["header"] + ["run"], rows)


def t_nao_peers() -> str:
    """The first five NAO iterations of every algorithm: pepper-adaptive's from its run at seed 0,
    the others as recorded."""
    e = load("nao_adaptive_s0")["algorithms"]["pepper-adaptive"]
    s = e["successes"]
    own = ["pepper-adaptive", " / ".join(str(s[str(i)]) for i in range(1, 6)),
           f"{round(e['fallen_mean'][5] * len(e['final']['return']))}", f"{e['seconds']:.0f} (a loaded host)"]
    r = load("nao_earlier")["peers"]
    return _table(r["header"], [own] + r["rows"])


TABLES = {
    "nao-peers": t_nao_peers,
    "nao-thirty": t_nao_thirty,
    "nao-variants": lambda: _stored("nao_earlier", "variants"),
    "arm": lambda: _curve_table("arm", THESIS),
    "arm-all": lambda: _curve_table("arm_all", seconds=True),
    "arm-variances": t_arm_variances,
    "arm-adaptive": t_arm_adaptive,
    "credit-ablation": lambda: _stored("arm_credit_ablation"),
    "league": lambda: _stored("league_quick"),
    "bukin": t_bukin,
    "ip": t_ip,
    "reacher": lambda: _gym_runs("reacher", REACHER, _reacher),
    "halfcheetah": lambda: _gym_runs("hc", HALFCHEETAH, _halfcheetah),
    "swimmer": lambda: _gym_runs("swimmer", SWIMMER, _swimmer),
    "reacher-eval": lambda: _stored("reacher_eval"),
    "nao-adaptive": t_nao_adaptive,
}


def _arm(algo: str, it: int, key: str = "return_mean", name: str = "arm") -> str:
    return f"{_at(load(name)['algorithms'][algo], key, it):.1f}"


def _bukin_value(algo: str, what: str) -> str:
    e = load("bukin")["algorithms"][algo]
    f = e["final"]["f"]
    if what == "f":
        return f"{statistics.median(f):.3g}"
    if what == "distance":
        return f"{statistics.median(e['final']['distance']):.3g}"
    return f"{sum(a < 10 for a in e['final']['angle_deg'])} of {len(f)}"


def _adaptive_std_range(it: int) -> str:
    """The range over s0 = 5, 15, 60 deg^2 of pepper-adaptive's std over trials at ``it``."""
    entries = [load(name) for name in ARM_RUNS.values()]
    vals = sorted(_at(r["algorithms"]["pepper-adaptive"], "return_std", it) for r in entries)
    return f"{vals[0]:.1f}-{vals[-1]:.1f}"


VALUES = {
    "arm.adaptive.std.19": lambda: _adaptive_std_range(19),
    "arm.adaptive.std.200": lambda: _adaptive_std_range(200),
    "arm.pepper.200": lambda: _arm("pepper", 200),
    "arm.baselines.200": lambda: "{:.1f}-{:.1f}".format(*sorted(
        _at(load("arm")["algorithms"][a], "return_mean", 200) for a in THESIS if not a.startswith("pepper"))[-2:]),
    "arm.isotropic.gap": lambda: "{:.1f}".format(max(
        abs(p - q) for p, q in zip(load("arm")["algorithms"]["pepper"]["return_mean"],
                                   load("arm")["algorithms"]["pepper-isotropic"]["return_mean"]))),
    "arm.power-joint.200": lambda: _arm("power-joint", 200),
    "bukin.pepper.f": lambda: _bukin_value("pepper", "f"),
    "bukin.pepper.distance": lambda: _bukin_value("pepper", "distance"),
    "bukin.pepper.aligned": lambda: _bukin_value("pepper", "aligned"),
    "bukin.adaptive.f": lambda: _bukin_value("pepper-adaptive", "f"),
    "bukin.sep-cmaes.f": lambda: _bukin_value("sep-cmaes", "f"),
}


IP_VALUE = re.compile(r"(ip_[\w-]+)\.(\d+)")
ARM_VALUE = re.compile(r"arm(5|15|60)\.([\w-]+)\.(\d+)")


def render_value(name: str) -> str:
    """One marked value: a name of :data:`VALUES`, ``armS.ALGO.IT`` (the arm's mean return
    of ALGO at iteration IT from s0 = S deg^2, one decimal) or ``ip_RUN.IT`` (the mean return
    at iteration IT of the InvertedPendulum run docs/results/ip_RUN.json)."""
    if name in VALUES:
        return VALUES[name]()
    m = IP_VALUE.fullmatch(name)
    if m is not None:
        e = next(iter(load(m[1])["algorithms"].values()))
        return f"{_at(e, 'return_mean', int(m[2])):.0f}"
    m = ARM_VALUE.fullmatch(name)
    if m is None:
        raise KeyError(f"no renderer for value {name!r}")
    return f"{_variance_mean(m[2], m[1], int(m[3])):.1f}"


_HELP_CACHE: dict[str, str] = {}


def help_text(cmd: str) -> str:
    """``python -m torch_pepper CMD --help`` of this checkout, 100 columns wide, fenced."""
    if cmd not in _HELP_CACHE:
        env = dict(os.environ, COLUMNS="100", NO_COLOR="1", PYTHON_COLORS="0",
                   PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        args = [sys.executable, "-m", "torch_pepper"] + ([] if cmd == "main" else [cmd]) + ["--help"]
        out = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, check=True).stdout
        _HELP_CACHE[cmd] = "```text\n" + out.rstrip() + "\n```\n"
    return _HELP_CACHE[cmd]


# ---------------------------------------------------------------- pages


def render(text: str) -> str:
    """``text`` with every marked table and value rewritten from the result files."""
    def table(m):
        if m["name"] not in TABLES:
            raise KeyError(f"no renderer for table {m['name']!r}")
        return m.group(1) + TABLES[m["name"]]() + m.group(4)

    def value(m):
        return m.group(1) + render_value(m["name"]) + m.group(4)

    def helps(m):
        return m.group(1) + help_text(m["name"]) + m.group(4)

    return HELP.sub(helps, VALUE.sub(value, BLOCK.sub(table, text)))


def markers(text: str) -> list[tuple[str, str]]:
    """The (kind, name) of every marker of ``text``: table, value or help."""
    return ([("table", m["name"]) for m in BLOCK.finditer(text)] + [("value", m["name"]) for m in VALUE.finditer(text)]
            + [("help", m["name"]) for m in HELP.finditer(text)])


def curves(dst: Path, sources: list[str]) -> None:
    """One figure of the learning curves of several runs' results.json (the first one's config)."""
    from torch_pepper.plotting import plot_curves

    merged = None
    for src in sources:
        path, _, label = src.partition("=")
        run = json.loads(Path(path).read_text())
        if label:
            (entry,) = run["algorithms"].values()
            run["algorithms"] = {label: entry}
        if merged is None:
            merged = run
        else:
            merged["algorithms"].update(run["algorithms"])
    plot_curves(merged, dst, ylabel="return of the mean policy")


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["curves"]:
        curves(Path(argv[1]), argv[2:])
        return 0
    if argv[:1] == ["extract"]:
        p = argparse.ArgumentParser(prog="pages.py extract")
        p.add_argument("src", type=Path)
        p.add_argument("dst", type=Path)
        p.add_argument("--command", required=True)
        p.add_argument("--commit", required=True)
        p.add_argument("--checkpoints", default=None, help="comma-separated iterations (default: all)")
        p.add_argument("--note", default=None)
        a = p.parse_args(argv[1:])
        its = [int(x) for x in a.checkpoints.split(",")] if a.checkpoints else None
        extract(a.src, a.dst, a.command, a.commit, its, a.note)
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check", action="store_true", help="exit 1 where a page differs; write nothing")
    a = p.parse_args(argv)
    stale = []
    for page in PAGES:
        path = ROOT / page
        old = path.read_text()
        new = render(old)
        if new != old:
            stale.append(page)
            if not a.check:
                path.write_text(new)
    if a.check and stale:
        print("differs from docs/results: " + ", ".join(stale), file=sys.stderr)
        return 1
    if not a.check and stale:
        print("rewrote " + ", ".join(stale))
    return 0


if __name__ == "__main__":
    sys.exit(main())
