"""The NAO success figure over several runs (e.g. one per seed): the share of all their
trials whose mean policy stands on one leg after each iteration, with its 95 % band.

    torch-pepper nao --algos pepper-adaptive,pepper --trials 10 --seed 0 --out runs/nao-s0
    torch-pepper nao --algos pepper-adaptive,pepper --trials 10 --seed 1 --out runs/nao-s1
    python examples/nao_successes.py runs/nao-s0 runs/nao-s1 --out runs/nao_successes.png

Each run folder's ``results.json`` holds ``"successes"`` per algorithm (every iteration);
each run writes its own ``successes.png`` too. This script only pools them.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from torch_pepper.plotting.nao import plot_successes


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="folders of torch-pepper nao runs (or their results.json)")
    ap.add_argument("--algos", default=None, help="comma-separated algorithms to draw (default: all in the runs)")
    default = Path(tempfile.gettempdir(), "torch-pepper", "nao_successes.png")
    ap.add_argument("--out", type=Path, default=default, help=f"the figure (default: {default})")
    args = ap.parse_args(argv)
    results = []
    for run in args.runs:
        path = run / "results.json" if run.is_dir() else run
        if not path.is_file():
            raise SystemExit(f"error: {path} does not exist: give the folder of a finished torch-pepper nao run")
        results.append(json.loads(path.read_text()))
    algos = None if args.algos is None else args.algos.split(",")
    print(plot_successes(results, args.out, algos=algos))


if __name__ == "__main__":
    main()
