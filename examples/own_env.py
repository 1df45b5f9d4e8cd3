"""PePPER on your own environment: any torchrl env, here Gymnasium's InvertedPendulum-v5.

``train`` wraps the env with the feature transforms, plays every rollout's ``Theta``, weighs
the (signed) returns by REPS and writes ``results.json`` like the command line
(``torch-pepper gym InvertedPendulum-v5`` is the same run). Needs ``pip install -e ".[gym]"``.

    python examples/own_env.py [OUT]

It writes into ``OUT`` (default: a folder in the system's temporary folder, outside the
checkout) and prints where.
"""

import sys
import tempfile
from pathlib import Path

import torch
from torchrl.envs import GymEnv

from torch_pepper import train
from torch_pepper.envs import GymFactory

torch.set_num_threads(1)  # small ops stepped one at a time: one thread is fastest

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.gettempdir(), "torch-pepper", "own_env")
results = train(
    GymFactory("InvertedPendulum-v5"),  # make_env(num_envs=n): Gymnasium's vector env, in torchrl
    algorithm=["pepper", "cmaes"],
    features="observation",  # a linear policy of the normalised state: it reacts to the start state
    iterations=20, rollouts=20, trials=4, seed=0,
    out=out,  # results.json, checkpoint.pt, policies.pt
)
print(f"results in {out / 'results.json'}")
for name, entry in results["algorithms"].items():
    print(f"{name}: mean-policy return {entry['return_mean'][0]:.0f} -> {entry['return_mean'][-1]:.0f}, "
          f"per trial {entry['final']['return']}")

# Any torchrl env works the same way; an open-loop movement needs a fixed start and an
# episode length (Pendulum-v1 starts at random, so time features alone learn little there):
print(train(lambda: GymEnv("Pendulum-v1"), features="time", max_steps=200, iterations=5, rollouts=10,
            progress=False)["algorithms"]["pepper"]["return_mean"])
