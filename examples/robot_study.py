"""Two robots share one study: the pybullet NAO learns to stand on one leg, each robot a
process of its own that talks to the study only through the command line.

    python examples/robot_study.py [--robots 2] [--iterations 3] [--rollouts 10] [--out DIR]

The driver makes the study (``torch-pepper study create``: 26 joints, 5 movement steps, the
NAO's 2 Gaussian time features, ``pepper-adaptive``) in an SQLite file under ``--out`` (a
temporary folder by default: nothing is written into the checkout), starts the robots, and
when they are done prints ``status``, draws ``plot`` and writes ``export``'s results.json.

A robot's controller (:func:`controller`) knows nothing of the library's learning: it asks
for a rollout (``{"id", "theta", "actions"}``), plays the asked joint trajectory (``actions``,
T x 26 offsets from the standing posture) on its NAO -- here pybullet's -- and tells the
per-step rewards (``{"id", "rewards"}``). A real NAO's controller would do the same with its
motors; a C++ or ROS controller would call the same commands.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  # the checkout (so that -m torch_pepper is this one)


def study_cli(*args: str, stdin: str | None = None) -> dict:
    """``torch-pepper study ARGS`` with JSON in and out (a non-zero exit raises, with its line)."""
    proc = subprocess.run([sys.executable, "-m", "torch_pepper", "study", *args], input=stdin, capture_output=True,
                          text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr.strip() or f"torch-pepper study {args[0]} exited {proc.returncode}")
    return json.loads(proc.stdout) if proc.stdout.strip() else {}


def controller(name: str, storage: str, iterations: int) -> None:
    """One robot: ask, play, tell, until the study has made ``iterations`` updates."""
    import torch

    from torch_pepper.envs.nao import NaoOneLegEnv

    torch.set_num_threads(1)
    nao = NaoOneLegEnv()  # one pybullet NAO (DIRECT), no rendering
    while True:
        rollout = study_cli("ask", name, "--storage", storage, "--timeout", "600")
        if rollout["iteration"] >= iterations:  # enough: give the rollout back for another robot
            study_cli("fail", name, "--storage", storage, "--id", str(rollout["id"]), "--reason", "robot stopped")
            break
        td = nao.episode_from_actions(torch.tensor(rollout["actions"]))  # [T]: the joint trajectory played
        rewards = td["next", "reward"].reshape(-1).tolist()  # T per-step rewards (0 after a fall)
        told = study_cli("tell", name, "--storage", storage, stdin=json.dumps({"id": rollout["id"],
                                                                                "rewards": rewards}))
        print(f"robot {os.getpid()}: rollout {rollout['id']:3d}, iteration {told['iteration']}, slot "
              f"{rollout['slot']:2d}, return {told['return']:.3f}{'  -> update' if told['updated'] else ''}",
              flush=True)
    nao.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--iterations", type=int, default=3, help="updates to make")
    p.add_argument("--rollouts", type=int, default=10, help="H rollouts an iteration")
    p.add_argument("--out", type=Path, default=None, help="folder for the study and its files (default: a temp dir)")
    p.add_argument("--controller", nargs=3, metavar=("NAME", "STORAGE", "ITERATIONS"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.controller:  # a robot process
        controller(args.controller[0], args.controller[1], int(args.controller[2]))
        return
    out = (args.out or Path(tempfile.mkdtemp(prefix="robot-study-"))).resolve()
    out.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{out}/nao.db"
    study_cli("create", "nao", "--storage", storage, "--action-dim", "26", "--steps", "5", "--bases", "2",
              "--feature-variance", "2", "--feature-spacing", "4", "--rollouts", str(args.rollouts), "--latent-dim",
              "5", "--init-variance", "0.01", "--algo", "pepper-adaptive")
    start = time.monotonic()
    robots = [subprocess.Popen([sys.executable, __file__, "--controller", "nao", storage, str(args.iterations)])
              for _ in range(args.robots)]
    codes = [r.wait() for r in robots]
    if any(codes):
        sys.exit(f"a robot exited with {codes}")
    status = subprocess.run([sys.executable, "-m", "torch_pepper", "study", "status", "nao", "--storage", storage],
                            capture_output=True, text=True, cwd=ROOT, check=False).stdout.strip()
    study_cli("plot", "nao", "--storage", storage, "--out", str(out / "curve.png"))
    study_cli("export", "nao", "--storage", storage, "--out", str(out))
    print(f"{status}\n{args.robots} robots, {time.monotonic() - start:.0f} s; study {storage}, learning curve "
          f"{out / 'curve.png'}, results {out / 'results.json'}")


if __name__ == "__main__":
    main()
