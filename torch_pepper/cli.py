"""``torch-pepper arm|nao|bukin [options]`` (also ``python -m torch_pepper``).

The defaults reproduce the thesis's setups (DESIGN "Command line").
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from .search import ALGORITHMS, COMPARISON
from .tasks import bukin as _bukin
from .tasks import nao as _nao

DEG2 = (math.pi / 180.0) ** 2

#: per command: algos, trials, iterations, rollouts, elites, latent_dim, init_variance (rad^2)
DEFAULTS = {
    "arm": dict(algos=",".join(COMPARISON), trials=30, iterations=200, rollouts=50, elites=25,
                latent_dim=11, init_variance=15 * DEG2, variance_floor=1e-6),
    "nao": dict(algos="pepper", trials=1, iterations=30, rollouts=20, elites=5,
                latent_dim=_nao.LATENT_DIM, init_variance=_nao.INIT_VARIANCE,
                variance_floor=_nao.VARIANCE_FLOOR),
    "bukin": dict(algos="pepper", trials=10, iterations=100, rollouts=20, elites=5, latent_dim=1,
                  init_variance=_bukin.INIT_VARIANCE, variance_floor=_bukin.VARIANCE_FLOOR),
}


def _latent_dim(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--latent-dim takes an integer or 'auto', not {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torch-pepper", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, d in DEFAULTS.items():
        p = sub.add_parser(name, help=f"the thesis's {name} experiment",
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.add_argument("--algos", default=d["algos"], help=f"comma-separated, from {','.join(ALGORITHMS)}")
        p.add_argument("--trials", type=int, default=d["trials"], help="independent trials, batched")
        p.add_argument("--iterations", type=int, default=d["iterations"], help="updates per trial")
        p.add_argument("--rollouts", type=int, default=d["rollouts"], help="H, rollouts per iteration")
        p.add_argument("--elites", type=int, default=d["elites"], help="k, best rollouts used per update")
        p.add_argument("--latent-dim", type=_latent_dim, default=d["latent_dim"],
                       help="n, PePPER's latent dims, or 'auto' (pruned and grown while learning)")
        p.add_argument("--init-variance", type=float, default=d["init_variance"],
                       help="s0, initial exploration variance per parameter (rad^2)")
        p.add_argument("--variance-floor", type=float, default=d["variance_floor"],
                       help="lower bound of every exploration variance after an update")
        p.add_argument("--estep", choices=["new-mean", "old-mean"], default="new-mean",
                       help="PePPER's E-step with the new mean (default) or the thesis's literal order")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--device", default="cpu")
        p.add_argument("--threads", type=int, default=1,
                       help="torch and BLAS threads: 1 is fastest for these small batched ops on 2 cores")
        p.add_argument("--out", type=Path, default=None, help=f"output folder (default runs/{name})")
        p.add_argument("--resume", type=Path, default=None, help="continue the run in this folder")
        p.add_argument("--no-progress", action="store_true", help="no progress bars")
        p.add_argument("--checkpoint-every", type=float, default=2.0,
                       help="least seconds between checkpoints, at least 10x the time one takes (0: after every iteration)")
        if name == "arm":
            p.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb", "none"],
                           help="torchrl logger for the per-iteration metrics (written under --out)")
        if name == "nao":
            p.add_argument("--workers", type=int, default=2, help="pybullet worker processes")
        if name == "bukin":
            p.add_argument("--temperature", type=float, default=_bukin.TEMPERATURE,
                           help="lambda of the reward exp(-lambda f)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    # numpy's BLAS too (pycma's eigendecompositions): with 2 threads on a busy 2-core
    # machine one 494 x 494 eigh took 1 s instead of 20 ms
    from threadpoolctl import threadpool_limits

    threadpool_limits(max(1, args.threads))
    torch.set_flush_denormal(True)  # far-off Gaussian features are float32 denormals: 8x slower matmuls
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        print(f"torch-pepper: unknown algorithm(s) {unknown}; choose from {', '.join(ALGORITHMS)}", file=sys.stderr)
        return 2
    if not 1 <= args.elites <= args.rollouts:
        print(f"torch-pepper: --elites {args.elites} must be between 1 and --rollouts {args.rollouts}", file=sys.stderr)
        return 2
    from .runner import RunConfig
    from .storage import load_checkpoint

    if args.resume is not None:  # the checkpoint's own configuration, so the run is the same
        out = args.resume
        cfg = RunConfig(**load_checkpoint(out)["config"])
    else:
        out = args.out or Path("runs") / args.command
        cfg = RunConfig(
            algos=algos, trials=args.trials, iterations=args.iterations, rollouts=args.rollouts,
            elites=args.elites, latent_dim=args.latent_dim, init_variance=args.init_variance,
            seed=args.seed, device=args.device, variance_floor=args.variance_floor, estep=args.estep,
            checkpoint_every=args.checkpoint_every,
        )
        if args.command == "bukin":
            cfg.extra["temperature"] = args.temperature
    progress, resume = not args.no_progress, args.resume is not None
    if args.command == "bukin":
        _bukin.run(cfg, out, progress=progress, resume=resume)
    elif args.command == "nao":
        _nao.run(cfg, out, progress=progress, workers=args.workers, resume=resume)
    elif args.command == "arm":
        from .tasks.arm import run

        run(cfg, out, progress=progress, logger=args.logger, resume=resume)
    print(f"results in {out}/results.json")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
