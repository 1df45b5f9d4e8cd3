"""TorchRL environments of the thesis's experiments, the transforms the actor needs, and the
feature transforms that put PePPER on any env."""

from __future__ import annotations

from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TensorDictPrimer, TransformedEnv

from ..modules.policies import THETA_KEY
from .arm import ArmTrackingEnv
from .bukin import BukinEnv, bukin6
from .feature_transforms import ObservationFeatures, TimeFeatures, feature_transform, with_features
from .gym import GymFactory

__all__ = ["ArmTrackingEnv", "BukinEnv", "GymFactory", "NaoOneLegEnv", "ObservationFeatures", "SeededEnvFactory",
           "TimeFeatures", "bukin6", "episodic_exploration", "feature_transform", "with_features"]


def episodic_exploration(env: EnvBase, policy) -> TransformedEnv:
    """Wrap ``env`` so that :class:`~torch_pepper.EpisodicActor` can hold its exploration.

    Adds torchrl's ``InitTracker`` (``"is_init"``: True on the first step of an episode) and a
    ``TensorDictPrimer`` for ``("exploration", "theta")`` (``(d, p)`` per env batch element),
    which carries the episode's ``Theta`` from step to step and into the collected data.
    """
    spec = Unbounded(shape=(policy.action_dim, policy.feature_dim), dtype=policy.M.dtype, device=env.device)
    return TransformedEnv(env, Compose(InitTracker(), TensorDictPrimer({THETA_KEY: spec}, expand_specs=True)))


class SeededEnvFactory:
    """An env factory that first seeds torch's global generator: one per collector worker.

    Worker processes start from the same RNG state, so an :class:`~torch_pepper.EpisodicActor`
    without a seed of its own, which draws from each worker's global generator, would draw
    the same exploration in every worker. Give each worker ``SeededEnvFactory(make_env,
    seed=i)``: the env is built inside the worker, so the seed lands there (picklable, for
    ``MultiSyncCollector`` and torchrl's distributed collectors alike). An
    ``EpisodicActor(policy, seed=s)`` draws in each worker from ``(s, the worker's torch
    seed)``, which this factory (or the collector's ``set_seed``) makes reproducible.
    """

    def __init__(self, make_env, seed: int) -> None:
        self.make_env, self.seed = make_env, int(seed)

    def __call__(self) -> EnvBase:
        import torch

        torch.manual_seed(self.seed)
        return self.make_env()


def __getattr__(name: str):
    if name == "NaoOneLegEnv":  # the NAO package is imported when asked for (pybullet: when a simulator is built)
        from .nao import NaoOneLegEnv

        return NaoOneLegEnv
    raise AttributeError(name)
