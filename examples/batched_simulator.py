"""A batched simulator of your own, plugged into the runner: the smallest real example.

The seam is one method, ``episode(theta)``: ``theta`` ``(*B, H, d, p)`` -- one parameter
matrix per rollout, ``B`` learners of ``H`` rollouts -- in, the episodes as a TensorDict
``[*B, H, T]`` out. Everything else (every algorithm of the registry, the evaluation of the
mean policy, ``results.json``, checkpoints, resume, worker processes) comes from the runner.
A GPU or many-core physics engine implements the same method with its own kernels.

Here: a point mass in the plane, pushed by the action ``a_t = Theta phi(t)`` (a force), steered
through a via point to a goal, all ``B x H`` rollouts stepped as one tensor program.

    python examples/batched_simulator.py            # every algorithm, 5 trials, into a temp folder
"""

from __future__ import annotations

import argparse
import tempfile

import torch
from tensordict import TensorDict

from torch_pepper.experiment import RunConfig, Task, run_task
from torch_pepper.modules.policies import THETA_KEY
from torch_pepper.modules.time_features import GaussianTimeFeatures


class PointMass:
    """A batched point mass: ``pos' = pos + dt vel``, ``vel' = vel + dt a``, from rest at the
    origin; reward ``exp(-|pos_t - target_t|)`` per step (so ``>= 0``, at most ``T``), the
    target the via point until half time, then the goal.

    ``episode(theta)``: ``(*B, H, 2, p)`` -> TensorDict ``[*B, H, T]`` with ``"features"``
    ``(p,)``, ``"action"`` ``(2,)``, ``("next", "reward")``, ``("next", "done")`` (the last
    step) and ``("exploration", "theta")``.
    """

    action_dim = 2

    def __init__(self, steps: int = 20, num_features: int = 5, dt: float = 0.1, dtype=torch.float64) -> None:
        self.T, self.dt, self.dtype = steps, dt, dtype
        spacing = (steps - 1) / (num_features - 1)  # centres evenly over 1..T
        basis = GaussianTimeFeatures(num_features, variance=spacing**2 / 3, spacing=spacing, first=1.0)
        self.phi = basis(torch.arange(1, steps + 1, dtype=dtype))  # (T, p)
        half = steps // 2
        self.target = torch.tensor([[1.0, 1.0]] * half + [[2.0, 0.0]] * (steps - half), dtype=dtype)  # (T, 2)

    @property
    def feature_dim(self) -> int:
        return self.phi.shape[-1]

    def episode(self, theta: torch.Tensor) -> TensorDict:
        lead = theta.shape[:-2]
        actions = torch.einsum("...dp,tp->...td", theta.to(self.dtype), self.phi)  # (*B, H, T, 2)
        vel = torch.cumsum(actions * self.dt, dim=-2)
        pos = torch.cumsum(vel * self.dt, dim=-2)
        reward = torch.exp(-(pos - self.target).norm(dim=-1, keepdim=True))  # (*B, H, T, 1)
        done = torch.zeros(*lead, self.T, 1, dtype=torch.bool)
        done[..., -1, :] = True
        return TensorDict({
            "features": self.phi.expand(*lead, *self.phi.shape),
            "action": actions,
            ("next", "reward"): reward,
            ("next", "done"): done,
            THETA_KEY: theta.unsqueeze(-3).expand(*lead, self.T, *theta.shape[-2:]),
        }, batch_size=[*lead, self.T])


def make_task(sim: PointMass | None = None) -> Task:
    """The runner's task of the simulator (``credit="episode"``: a step's reward depends on the
    actions before it, through the dynamics)."""
    sim = sim or PointMass()
    return Task(name="point-mass", env=sim, action_dim=sim.action_dim, feature_dim=sim.feature_dim,
                dtype=sim.dtype, credit="episode")


def main() -> None:
    from torch_pepper.names import ALGORITHMS, installed

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = RunConfig(algos=installed(ALGORITHMS), trials=args.trials, iterations=args.iterations, rollouts=20,
                    elites=10, latent_dim=1, init_variance=4.0)
    with tempfile.TemporaryDirectory() as scratch:
        results = run_task(make_task(), cfg, args.out or scratch, progress=True)
    for name, entry in results["algorithms"].items():
        print(f"{name:>16}: return of the mean policy {entry['return_mean'][0]:6.2f} -> {entry['return_mean'][-1]:6.2f}")


if __name__ == "__main__":
    main()
