"""The policies in TorchRL form: :class:`EpisodicActor` draws a rollout's exploration when an
episode starts and holds it for the episode."""

from __future__ import annotations

import hashlib
import os
import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from .policies import THETA_KEY, EpisodicPolicy, apply_theta

__all__ = ["EpisodicActor"]


def _stream_seed(*parts: int | None) -> int:
    """A 63-bit seed mixed from ``parts`` (a hash: nearby inputs give unrelated streams)."""
    digest = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


class EpisodicActor(TensorDictModuleBase):
    """A policy in TorchRL form: reads ``"features"``, writes ``"action"``.

    The exploration ``Theta_h`` is drawn when an episode starts (``"is_init"``, from
    torchrl's ``InitTracker`` transform) and held in the TensorDict under
    ``("exploration", "theta")``, carried from step to step by a ``TensorDictPrimer``: use
    :func:`torch_pepper.envs.episodic_exploration` to add both transforms to an env. With
    torchrl's exploration type ``DETERMINISTIC``/``MEAN``/``MODE`` it acts with the mean
    ``M phi``. The env's batch is ``(*B, *R)``: the policy's learner dims then rollouts.
    The features are cast to the policy's dtype and device, the action back to the
    features' (a float64 policy acts in a float32 env).

    Args:
        policy: a :class:`PePPERPolicy` or :class:`PoWERPolicy`.
        generator: draws the exploration in the process that built the actor (seed it for
            reproducible rollouts); its ``initial_seed()`` is the actor's :attr:`seed`.
        seed: instead of ``generator``: the actor draws from ``torch.Generator().manual_seed(seed)``.

    Worker processes (torchrl's ``MultiSyncCollector`` and other multiprocess collectors,
    fork or spawn): the actor pickles (a generator travels as its state, never as a shared
    tensor), and in any process other than the one that built it, it draws from its own
    stream, seeded from ``(seed, torch.initial_seed())`` of that process -- so the workers
    explore differently, and reproducibly when they are seeded (``collector.set_seed(s)``
    seeds each worker with its own seed; so does
    :class:`~torch_pepper.envs.SeededEnvFactory`). Without ``seed``/``generator`` a seeded
    worker draws from its global generator, as it always did. A worker whose
    ``torch.initial_seed()`` equals the building process's (not seeded: forked) mixes its
    process id into the stream, so the workers still differ, and warns once that
    exploration is then not reproducible.
    """

    in_keys = ["features", "is_init", THETA_KEY]
    out_keys = ["action", THETA_KEY]

    def __init__(
        self, policy: EpisodicPolicy, generator: torch.Generator | None = None, *, seed: int | None = None
    ) -> None:
        super().__init__()
        if seed is not None:
            if generator is not None:
                raise ValueError("EpisodicActor takes a generator or a seed, not both")
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
            generator = torch.Generator(device=policy.M.device).manual_seed(seed)
        self.policy = policy
        self.generator = generator
        #: the seed the exploration streams derive from (``generator.initial_seed()``; None: none given)
        self.seed = None if generator is None else int(generator.initial_seed())
        self._home = (os.getpid(), torch.initial_seed())  # the building process and its seed
        self._stream: tuple[int, int, torch.Generator | None] | None = None  # a worker's (pid, seed, generator)

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        gen = state.pop("generator")
        # a torch.Generator pickles its state as a tensor, which torch.multiprocessing shares
        # through a file descriptor that is gone before a spawned worker reads it ("unable to
        # resize file"): the state travels as bytes instead
        state["_generator_state"] = None if gen is None else (str(gen.device), bytes(gen.get_state().tolist()))
        state["_stream"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        saved = state.pop("_generator_state", None)
        super().__setstate__(state)
        gen = None
        if saved is not None:
            gen = torch.Generator(device=saved[0])
            gen.set_state(torch.tensor(list(saved[1]), dtype=torch.uint8))
        self.generator = gen

    def _process_generator(self) -> torch.Generator | None:
        """The generator this process draws from (None: torch's global one)."""
        pid = os.getpid()
        if pid == self._home[0]:
            return self.generator
        seed_now = torch.initial_seed()
        if self._stream is not None and self._stream[:2] == (pid, seed_now):
            return self._stream[2]
        unseeded = seed_now == self._home[1]
        if self.seed is None and not unseeded:
            gen = None  # a seeded worker's global generator, as without the actor's own seed
        else:
            parts = (self.seed, seed_now, pid) if unseeded else (self.seed, seed_now)
            gen = torch.Generator(device=self.policy.M.device).manual_seed(_stream_seed(*parts))
            if unseeded:
                warnings.warn(
                    "EpisodicActor runs in a worker process whose torch seed is the building "
                    "process's (the workers were not seeded): its exploration stream mixes in the "
                    "process id, so workers differ but runs are not reproducible; seed the workers "
                    "(collector.set_seed(seed), or torch_pepper.envs.SeededEnvFactory)",
                    RuntimeWarning,
                    stacklevel=3,
                )
        self._stream = (pid, seed_now, gen)
        return gen

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        features = tensordict.get("features")
        M = self.policy.M
        phi = features.to(dtype=M.dtype, device=M.device)  # no-op when they match
        nb = len(self.policy.batch_shape)
        R = tuple(tensordict.batch_size[nb:])
        if exploration_type() in (ExplorationType.RANDOM, None):
            is_init = tensordict.get("is_init", None)
            held = tensordict.get(THETA_KEY, None)
            if held is None or is_init is None:
                raise KeyError(
                    "EpisodicActor needs 'is_init' and ('exploration', 'theta') in the "
                    "TensorDict: wrap the env with torch_pepper.envs.episodic_exploration(env, policy)"
                )
            with torch.no_grad():
                fresh = self.policy.sample_theta(R, self._process_generator())
            theta = held.to(dtype=M.dtype, device=M.device)
            theta = torch.where(is_init.to(M.device)[..., None], fresh, theta)  # (*B, *R, d, p)
            tensordict.set(THETA_KEY, theta.to(dtype=held.dtype, device=held.device))
            action = apply_theta(theta, phi, self.policy.batch_shape)
        else:
            action = self.policy(phi)
        tensordict.set("action", action.detach().to(dtype=features.dtype, device=features.device))
        return tensordict
