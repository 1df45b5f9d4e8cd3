"""NAO learns to stand on its right leg with PePPER, written with the library's public pieces.

    python examples/nao_one_leg.py [--iterations 30] [--workers 2] [--seed 0] [--out FILE]

The loop of ``torch-pepper nao`` (thesis Sec. 4.2), top to bottom: draw 20 rollouts'
parameters ``Theta_h = M + W Z_h^T + E_h`` (each held for its whole episode), run them in
pybullet, keep the 5 best and update ``M``, ``W``, ``D`` in closed form (Alg. 2). The robot
starts from ``M = 0``: it just stands.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from torch_pepper import PePPERLoss, PePPERPolicy
from torch_pepper.envs.nao import NUM_FEATURES, NaoOneLegEnv, succeeded
from torch_pepper.rollouts.nao import NaoRolloutPool
from torch_pepper.plotting.nao import save_pose_grid
from torch_pepper.tasks import TASKS

DEFAULTS = TASKS["nao"].defaults  # the documented choices of torch-pepper nao


@dataclass
class Args:
    iterations: int = 30
    """EM updates"""
    rollouts: int = 20
    """H, rollouts per iteration"""
    elites: int = 5
    """k, the best rollouts each update uses"""
    latent_dim: int = DEFAULTS["latent_dim"]
    """n, PePPER's latent dims"""
    init_variance: float = DEFAULTS["init_variance"]
    """s0 (rad^2 per parameter), half in W, half in D"""
    variance_floor: float = DEFAULTS["variance_floor"]
    """lower bound of D after an update (rad^2)"""
    workers: int = 2
    """pybullet worker processes (1: simulate in this process)"""
    seed: int = 0
    """seed of every random draw"""
    out: Path = Path(tempfile.gettempdir(), "torch-pepper", "nao_one_leg.png")
    """where the final pose goes (default: the system's temporary folder, outside the checkout)"""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=f.type if callable(f.type) else type(f.default),
                            default=f.default)
    return Args(**vars(parser.parse_args()))


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)

    # env: whole episodes from parameters theta (H, 26, 2) -> TensorDict [H, T=5]
    env = NaoRolloutPool(args.workers) if args.workers > 1 else NaoOneLegEnv([args.rollouts])
    evaluator = NaoOneLegEnv([1])  # the mean policy, in this process

    # policy: M = 0 (stand), W0 ~ N(0, s0 / 2n), D0 = s0 / 2; loss: the 5 best rollouts
    policy = PePPERPolicy(action_dim=26, feature_dim=NUM_FEATURES, latent_dim=args.latent_dim,
                          noise="diagonal", init_variance=args.init_variance, generator=generator)
    loss = PePPERLoss(policy, elites=args.elites, variance_floor=args.variance_floor)

    start = time.perf_counter()
    for it in range(1, args.iterations + 1):
        # 1. explore: one Theta per rollout, held for the episode (parameter-space exploration)
        theta = policy.sample_theta(args.rollouts, generator)  # (H, 26, 2)
        td = env.episode(theta)  # [H, T]: features, action, ("next", "reward"), ("next", "done"), ...

        # 2. closed-form EM update of M, W, D from the k best rollouts (Alg. 2)
        info = loss.em_step(td)

        # 3. evaluate the mean policy M
        mean = evaluator.episode(policy.M.detach().unsqueeze(0))[0]  # [T]
        foot = mean["next", "left_foot_height"][-1].item()
        held = mean["next", "held_seconds"][-1].item()
        fell = bool(mean["next", "fallen"].any())
        ok = succeeded(foot, held, fell)  # sole >= 3 cm, held >= 1 s, no fall
        print(f"iteration {it:2d}  {time.perf_counter() - start:6.1f} s  "
              f"rollouts fell {td['next', 'fallen'].any(-2).float().mean().item():4.0%}  "
              f"exploration {info['exploration_variance'].item():.2e} rad^2  | mean policy: "
              f"left sole {100 * foot:5.1f} cm, held {held:3.1f} s{', FELL' if fell else ''}"
              f"{'  <- stands on one leg' if ok else ''}")

    if isinstance(env, NaoRolloutPool):
        env.close()
    image = evaluator.render_pose(theta=policy.M.detach())
    print("final pose:", save_pose_grid(args.out, [image], [f"after {args.iterations} iterations"]))


if __name__ == "__main__":
    main()
