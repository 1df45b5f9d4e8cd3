"""Where pepper-adaptive's lead on the arm comes from: the same REPS feature credit for PoWER.

``pepper-adaptive`` credits each step of an arm rollout by the rewards of the steps its
features drive (``credit="features"``: the arm is kinematic, a step's reward depends on that
step's joint angles alone). The credit is a property of the weighting, not of PePPER, so
``PoWERLoss`` takes it too. This script runs, on the same arm and with the same evaluations:

- ``pepper-adaptive`` (REPS, feature credit, c = 0.5, n = 11; :func:`make_search`),
- ``power-joint`` with the same REPS feature credit (beyond the thesis's top-k baseline),
- ``power-joint`` as the arm command runs it (top 25, reward-to-go),

and prints the mean return of the mean policy over the trials at iterations 19/50/100/200.

    python examples/credit_ablation.py --init-variance 0.004569 --trials 30
"""

import argparse
import math

import torch

from torch_pepper import PoWERLoss, PoWERPolicy
from torch_pepper.search import EMSearch, make_search
from torch_pepper.tasks.arm import make_task

CHECKPOINTS = (19, 50, 100, 200)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init-variance", type=float, default=15 * (math.pi / 180) ** 2, help="s0, rad^2")
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    env = make_task().env
    common = dict(action_dim=26, feature_dim=19, batch_shape=(args.trials,), rollouts=50,
                  init_variance=args.init_variance, seed=args.seed)

    def power_joint_reps() -> EMSearch:
        g = torch.Generator().manual_seed(args.seed)
        policy = PoWERPolicy(action_dim=26, feature_dim=19, covariance="joint",
                             init_variance=args.init_variance, batch_shape=(args.trials,))
        loss = PoWERLoss(policy, weighting="reps", epsilon=1.0, credit="features")
        return EMSearch(policy, loss, rollouts=50, generator=g)

    searches = {
        "pepper-adaptive": make_search("pepper-adaptive", elites=25, latent_dim=11, credit="features", **common),
        "power-joint, REPS feature credit": power_joint_reps(),
        "power-joint (top 25)": make_search("power-joint", elites=25, **common),
    }
    print(f"s0 = {args.init_variance / (math.pi / 180) ** 2:.1f} deg^2, {args.trials} trials; "
          f"mean return at iterations {CHECKPOINTS}")
    for name, search in searches.items():
        row = []
        for it in range(1, args.iterations + 1):
            search.tell(env.episode(search.ask()))
            if it in CHECKPOINTS:
                ret = env.episode(search.mean.unsqueeze(-3))["next", "reward"].sum((-3, -2, -1))
                row.append(f"{ret.mean().item():6.2f}")
        print(f"{name:34s}", " ".join(row), flush=True)


if __name__ == "__main__":
    main()
