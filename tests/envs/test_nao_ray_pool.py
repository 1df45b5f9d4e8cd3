"""NAO's episodes on Ray actors (``NaoRayPool``, a cluster of two nodes): the episodes of the
local pool with as many workers, and an actor that dies has its episodes run again."""

import pytest
import torch

pytest.importorskip("ray", reason="the [ray] extra is not installed")

from torch_pepper.envs.nao import NaoRolloutPool  # noqa: E402
from torch_pepper.envs.nao.ray_pool import NaoRayPool  # noqa: E402

torch.set_num_threads(1)


def test_ray_actors_play_the_local_pools_episodes_and_replace_a_dead_one(ray_cluster):
    g = torch.Generator().manual_seed(0)
    draws = [0.1 * torch.randn(6, 26, 2, generator=g) for _ in range(3)] + [torch.zeros(1, 26, 2)]
    with NaoRolloutPool(2) as local:
        expected = [local.episode(theta) for theta in draws]
    pool = NaoRayPool(ray_cluster, 2)
    try:
        played = [pool.episode(draws[0]), pool.episode(draws[1])]
        pool.kill_actor(0)
        with pytest.warns(RuntimeWarning, match="actor 0 died while simulating episodes 0-2 of 6; a fresh actor"):
            played.append(pool.episode(draws[2]))
        played.append(pool.episode(draws[3]))  # a smaller call: the mean policy's evaluation
    finally:
        pool.close()
    for want, got in zip(expected, played):
        assert got.batch_size == want.batch_size
        assert set(got.keys(True, True)) == set(want.keys(True, True))
        for key in want.keys(True, True):
            assert torch.equal(got[key], want[key]), key
