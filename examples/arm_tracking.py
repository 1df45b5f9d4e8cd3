"""Train PePPER on the 26-joint arm with torchrl's Collector, as a TorchRL user would.

The env is a batched torchrl EnvBase ([learners, rollouts]); `episodic_exploration` adds the
InitTracker and the primer that hold each rollout's exploration; the `EpisodicActor` draws it
at every episode start; the collector returns TensorDicts [learners, rollouts, time] that go
straight into the loss's closed-form `em_step`. (`torch-pepper arm` runs the same maths
through the faster vectorised `env.episode`.)

    python examples/arm_tracking.py
"""

import torch
from torchrl.collectors import Collector

from torch_pepper import EpisodicActor, PePPERLoss, PePPERPolicy
from torch_pepper.envs import ArmTrackingEnv, episodic_exploration

torch.set_num_threads(1)
torch.set_flush_denormal(True)  # features far from their centres are subnormal floats: slow on CPUs
LEARNERS, ROLLOUTS, ELITES, T, ITERATIONS = 4, 50, 25, 50, 40

policy = PePPERPolicy(action_dim=26, feature_dim=19, latent_dim=11, batch_shape=(LEARNERS,),
                      generator=torch.Generator().manual_seed(0))
env = episodic_exploration(ArmTrackingEnv(num_joints=26, batch_size=(LEARNERS, ROLLOUTS)), policy)
actor = EpisodicActor(policy, generator=torch.Generator().manual_seed(1))
loss = PePPERLoss(policy, elites=ELITES)
frames = LEARNERS * ROLLOUTS * T  # one episode per rollout per batch
collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames * ITERATIONS)

for it, td in enumerate(collector, start=1):  # td: [LEARNERS, ROLLOUTS, T]
    info = loss.em_step(td)
    if it % 10 == 0:
        mean_td = env.base_env.episode(policy.M.detach().unsqueeze(1))  # the mean policy, 1 rollout
        ret = mean_td["next", "reward"].sum((-2, -1)).squeeze(-1)
        print(f"iteration {it:3d}: mean-policy return {ret.mean():.2f} +- {ret.std():.2f} (max 50), "
              f"ESS {info['ess'].mean():.1f}")
collector.shutdown()
