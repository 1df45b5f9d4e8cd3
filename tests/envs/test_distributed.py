"""Rollouts through torchrl's distributed collector backend (torch.distributed), with local
worker processes started by its "mp" launcher -- the same code spreads over several hosts."""

import socket

import torch
from torchrl.collectors.distributed import DistributedCollector

from torch_pepper import EpisodicActor, PePPERLoss, PePPERPolicy
from torch_pepper.envs import ArmTrackingEnv, SeededEnvFactory, episodic_exploration

T = 5


def make_policy():
    return PePPERPolicy(action_dim=3, feature_dim=3, latent_dim=2, init_variance=0.05, batch_shape=(2,),
                        generator=torch.Generator().manual_seed(0))


def make_env():
    return episodic_exploration(ArmTrackingEnv(num_joints=3, horizon=T, num_features=3, batch_size=(2, 4)), make_policy())


def free_port() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def test_distributed_sync_collector_with_local_workers():
    policy = make_policy()
    frames = 2 * 2 * 4 * T  # 2 workers x one episode of the [2 learners, 4 rollouts] batch
    # DistributedCollector(sync=True): in torchrl 0.14.1 DistributedSyncCollector returned
    # one worker's batch in every worker's slot (seen here), so the synchronous mode of the
    # general collector is used
    collector = DistributedCollector(
        [SeededEnvFactory(make_env, seed=i) for i in range(2)], EpisodicActor(policy),
        frames_per_batch=frames, total_frames=2 * frames, launcher="mp", tcp_port=free_port(), sync=True,
    )
    try:
        batches = [td for td in collector]
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for td in batches:
        assert td.batch_size == torch.Size([2, 2, 4, T])  # [workers, learners, rollouts, time]
        theta = td["exploration", "theta"]
        assert torch.equal(theta, theta[..., :1, :, :].expand_as(theta))  # held for the episode
        assert (theta[0, ..., 0, :, :] - theta[1, ..., 0, :, :]).abs().amin(dim=(-1, -2)).min() > 0  # workers differ
        assert torch.allclose(td["action"], (theta @ td["features"].unsqueeze(-1)).squeeze(-1), atol=1e-6)
    # the workers drew different exploration: no rollout of one equals any rollout of the other
    first = batches[0]["exploration", "theta"][..., 0, :, :]  # (workers, learners, rollouts, d, p)
    gap = (first[0].unsqueeze(-3) - first[1].unsqueeze(-4)).abs().amax(dim=(-1, -2))  # (2, 4, 4)
    assert gap.min() > 1e-4
    # the two workers' episodes are more rollouts of the same learners: [learners, 8 rollouts, T]
    td = torch.cat([batches[0][0], batches[0][1]], dim=1)
    out = PePPERLoss(policy, elites=4).em_step(td)
    assert out["ess"].shape == (2,)
    # the same update on the same 8 rollouts played in this process through the vectorised episode
    theta = td["exploration", "theta"][..., 0, :, :]  # (2, 8, d, p)
    local = ArmTrackingEnv(num_joints=3, horizon=T, num_features=3, batch_size=(2, 8)).episode(theta)
    assert torch.allclose(td["next", "reward"], local["next", "reward"], atol=1e-5)
    reference = make_policy()
    PePPERLoss(reference, elites=4).em_step(local)
    for (name, p), (_, q) in zip(policy.named_parameters(), reference.named_parameters()):
        assert torch.allclose(p, q, atol=1e-4), name
    # ... and one worker's rollouts alone give another update: the concatenation matters
    alone = make_policy()
    PePPERLoss(alone, elites=4).em_step(batches[0][0])
    assert not torch.allclose(alone.M, policy.M, atol=1e-3)
