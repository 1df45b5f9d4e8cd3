"""The default ``torch-pepper arm`` run (the thesis's seven algorithms, 30 trials x 200
iterations x 50 rollouts) in one process and in worker processes, in this one process
invocation so the ratio compares like with like; checks that both give the same results.

pycma's CMA-ES is most of a one-process run (it loops over its 30 strategies in Python);
with two workers its trials are split between them and the six batched EM algorithms fill
in, so the floor is about half the one-process time (the per-algorithm seconds below).

    python benchmarks/parallel.py [--workers 2] [--iterations 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import torch
from threadpoolctl import threadpool_limits

from torch_pepper.names import COMPARISON
from torch_pepper.experiment import RunConfig, run_task
from torch_pepper.tasks import ARM
from torch_pepper.tasks.arm import FinalMeans, make_task

sys.path.insert(0, str(Path(__file__).parent))
from arm import hardware  # noqa: E402


def timed(cfg: RunConfig, out: Path, workers: int) -> tuple[float, dict]:
    build = partial(make_task, on_iteration=FinalMeans(cfg.iterations, cfg.trials))
    t0 = time.perf_counter()
    res = run_task(build(), cfg, out, progress=False, workers=workers, make_task=build)
    return time.perf_counter() - t0, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    threadpool_limits(args.threads)
    torch.set_flush_denormal(True)  # as the command line does
    d = dict(ARM.defaults)
    cfg = RunConfig(algos=list(COMPARISON), trials=d["trials"], iterations=args.iterations, rollouts=d["rollouts"],
                    elites=d["elites"], latent_dim=d["latent_dim"], init_variance=d["init_variance"],
                    variance_floor=d["variance_floor"])
    with tempfile.TemporaryDirectory() as tmp:
        one, serial = timed(cfg, Path(tmp, "one"), 1)
        many, parallel = timed(cfg, Path(tmp, "many"), args.workers)
    strip = lambda r: json.dumps({a: {k: v for k, v in e.items() if k != "seconds"} for a, e in r["algorithms"].items()})
    print(f"# default arm run ({len(cfg.algos)} algorithms, {cfg.trials} trials x {cfg.iterations} iterations "
          f"x {cfg.rollouts} rollouts), {hardware()}, {args.threads} thread(s) per process")
    print(f"one process:   {one:7.1f} s")
    print(f"{args.workers} workers:     {many:7.1f} s   ({one / many:.2f}x faster)")
    print(f"results identical: {strip(serial) == strip(parallel)}")
    print("per algorithm (one process): " + ", ".join(
        f"{a} {e['seconds']:.1f} s" for a, e in serial["algorithms"].items()))


if __name__ == "__main__":
    main()
