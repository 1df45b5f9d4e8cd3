"""PePPER on the sixth Bukin function (thesis Sec. 4.3), written with the Python API.

The same run as ``torch-pepper bukin`` (one trial here): a 2-d point is the policy's mean
``M`` (d = 2, p = 1, phi = 1), 20 samples per iteration, the 5 best, n = 1. The reward is the
signed ``-f``; the loss turns it into ``exp(-lambda f)`` in log space (``temperature``).

    python examples/bukin.py
"""

import torch

from torch_pepper import PePPERLoss, PePPERPolicy
from torch_pepper.envs import BukinEnv
from torch_pepper.tasks import TASKS
from torch_pepper.tasks.bukin import ridge_angle_deg

torch.set_num_threads(1)
g = torch.Generator().manual_seed(0)
# the command's documented choices: s0 = 4, lambda = 0.01, a numerical variance floor of 1e-28
defaults = TASKS["bukin"].defaults

env = BukinEnv(dtype=torch.float64)
policy = PePPERPolicy(action_dim=2, feature_dim=1, latent_dim=1, init_variance=defaults["init_variance"],
                      generator=g, dtype=torch.float64)
with torch.no_grad():
    policy.M.copy_(torch.tensor([[-12.0], [2.5]]))  # start off the ridge
loss = PePPERLoss(policy, elites=5, temperature=defaults["temperature"],
                  variance_floor=defaults["variance_floor"])

for it in range(1, 101):
    theta = policy.sample_theta(20, g)  # (20, 2, 1): 20 points
    td = env.episode(theta)             # TensorDict [20, 1] with ("next", "reward") = -f
    info = loss.em_step(td)             # closed-form EM update of M, W, D
    if it in (1, 5, 10, 25, 50, 100):
        xy = policy.M.detach()[:, 0]
        f = env.episode(policy.M.detach().unsqueeze(0))["next", "f"].item()
        angle = ridge_angle_deg(xy, policy.W.detach()[:, 0]).item()
        print(f"iteration {it:3d}: mean ({xy[0]:7.3f}, {xy[1]:6.3f})  f {f:8.4f}  "
              f"W vs ridge {angle:5.1f} deg  ESS {info['ess'].item():.2f}")
