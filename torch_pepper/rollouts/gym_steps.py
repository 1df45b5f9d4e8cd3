"""A pass's step loop on Gymnasium's synchronous vector env itself, past torchrl's wrapper:
:func:`direct_steps` finds the envs it can play, :class:`DirectGymSteps` plays them.

Why beside torchrl's loop: a step of torchrl's ``GymWrapper`` over a vector env costs about
1 ms whatever the number of copies (a TensorDict per step, the spec encodings, and the
terminal-observation reader, which walks Gymnasium's info entries copy by copy), about 15
HalfCheetah copies' physics (0.07 ms each, 2 cores, 24 GiB). So the step time hardly falls
when a pass's copies are split over workers: 20 copies stepped 1.27x as fast as 10, where
the physics would allow 2x. The same pass stepped here costs about 0.2 ms besides the copies.

What is played is the env's own: the seeding and the reset at the start of a pass stay
torchrl's (:class:`~torch_pepper.rollouts.passes.PassPlayer` does them), the copies are the
same Gymnasium env's, and the features are computed by the feature transforms' own
functions, in the same dtypes (observations, rewards and actions cast as the wrapper's specs
cast them). A test checks the passes against torchrl's step loop bit for bit. Only the envs
whose steps can be replayed exactly are taken (see :func:`direct_steps`); every other env
keeps torchrl's loop.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torchrl.envs import CatTensors, Compose, EnvBase, StepCounter, TransformedEnv

from ..envs.feature_transforms import ObservationFeatures, TimeFeatures, observation_features

__all__ = ["DirectGymSteps", "direct_steps"]


def _gym_vector(env: EnvBase):
    """The Gymnasium ``SyncVectorEnv`` under torchrl's ``GymWrapper`` and its
    ``VecGymEnvTransform`` (the layout ``GymWrapper(vector env)`` builds), else None."""
    try:
        import gymnasium as gym
        from torchrl.envs.libs.gym import GymWrapper
        from torchrl.envs.transforms import VecGymEnvTransform
    except ModuleNotFoundError:
        return None
    if not (isinstance(env, TransformedEnv) and isinstance(env.transform, VecGymEnvTransform)
            and not env.transform.native_autoreset and type(env.base_env) is GymWrapper):
        return None
    wrapper = env.base_env
    vec = wrapper._env
    if not isinstance(vec, gym.vector.SyncVectorEnv) or getattr(wrapper, "wrapper_frame_skip", 1) != 1:
        return None
    if vec.metadata.get("autoreset_mode") != gym.vector.AutoresetMode.SAME_STEP or wrapper.from_pixels:
        return None
    if not (isinstance(vec.single_observation_space, gym.spaces.Box)
            and isinstance(vec.single_action_space, gym.spaces.Box)):
        return None
    return vec


def direct_steps(env: EnvBase, max_steps: int) -> DirectGymSteps | None:
    """The direct step loop of ``env``, a featured env, or None where torchrl's loop must play.

    Taken: the feature transforms of :func:`~torch_pepper.envs.feature_transform` (a
    ``StepCounter`` that truncates no earlier than ``max_steps``, :class:`TimeFeatures`,
    :class:`ObservationFeatures` of the ``"observation"`` entry, the ``CatTensors`` that
    joins both) over torchrl's ``GymWrapper`` of Gymnasium's ``SyncVectorEnv`` of Box
    observations and actions, resetting in the same step (``GymFactory``'s envs), on the CPU,
    without frame skip or pixels. Any other transform or env: None.
    """
    if not isinstance(env, TransformedEnv) or (env.device is not None and env.device.type != "cpu"):
        return None  # the steps' numpy arrays become CPU tensors
    env.observation_spec  # builds the transforms' specs: ObservationFeatures finds its keys there
    parts = list(env.transform.transforms) if isinstance(env.transform, Compose) else [env.transform]
    counter = next((t for t in parts if isinstance(t, StepCounter)), None)
    time = next((t for t in parts if isinstance(t, TimeFeatures)), None)
    obs = next((t for t in parts if isinstance(t, ObservationFeatures)), None)
    cat = next((t for t in parts if isinstance(t, CatTensors)), None)
    if len(parts) != sum(t is not None for t in (counter, time, obs, cat)):
        return None
    if counter is not None and counter.max_steps is not None and counter.max_steps < max_steps:
        return None  # it would truncate (and partially reset) inside a pass
    if (time is not None and counter is None) or (obs is not None and list(obs.in_keys) != ["observation"]):
        return None
    joined = [time.out_keys[0], obs.out_keys[0]] if time is not None and obs is not None else None
    if (cat is None) != (joined is None) or (cat is not None and (list(cat.in_keys) != joined or cat.dim != -1)):
        return None
    if (cat.out_keys[0] if cat is not None else (time or obs).out_keys[0]) != "features":
        return None
    vec = _gym_vector(env.base_env)
    return None if vec is None else DirectGymSteps(env, vec, counter, time, obs)


class DirectGymSteps:
    """Steps a pass on the Gymnasium vector env under ``env`` (built by :func:`direct_steps`).

    ``play(td, act, real, max_steps)``: from the reset TensorDict ``td`` (``[n]``, torchrl's,
    with ``"features"``), plays the actions ``act(phi_t)`` ``(n, d)`` until each of
    the first ``real`` rows has ended or ``max_steps`` steps -> ``{key: (n, T, m)}`` buffers of
    ``"features"``, ``("next", "reward")``, ``("next", "done")`` and ``"observation"`` (when
    observation features read it), in the wrapper's dtypes, zero after the last step played:
    what torchrl's loop in ``PassPlayer`` records. :attr:`trailing`: each key's per-row shape.
    """

    def __init__(self, env: EnvBase, vec, counter: StepCounter | None, time: TimeFeatures | None,
                 obs: ObservationFeatures | None) -> None:
        self.vec, self.counter, self.time, self.obs = vec, counter, time, obs
        spec = env.observation_spec
        self.obs_dtype = spec["observation"].dtype if obs is not None else None
        self.reward_dtype = env.reward_spec.dtype
        self.action_shape, self.action_dtype = env.action_spec.shape, env.action_spec.dtype
        self.limit = None if counter is None else counter.max_steps
        self.trailing = {key: spec[key].shape[len(env.batch_size):] for key in ["features"] + (["observation"] if obs else [])}
        self.trailing[("next", "reward")] = env.reward_spec.shape[len(env.batch_size):]
        self.trailing[("next", "done")] = env.full_done_spec["done"].shape[len(env.batch_size):]

    def features(self, observation: Tensor | None, count: Tensor | None) -> Tensor:
        """The features of observations ``(n, o)`` and step counts ``(n, 1)``, as the transforms compute them."""
        of = None if self.obs is None else observation_features(observation, self.obs.loc, self.obs.scale,
                                                                bias=self.obs.bias, clip=self.obs.clip)
        tf = None if self.time is None else self.time._apply_transform(count)
        return of if tf is None else tf if of is None else torch.cat([tf, of], -1)

    def play(self, td, act: Callable[[Tensor], Tensor], real: int, max_steps: int) -> dict:
        n, T = td.batch_size.numel(), max_steps
        observation = td.get("observation").reshape(n, -1) if self.obs is not None else None
        count = td.get("step_count").reshape(n, 1) if self.counter is not None else None
        phi = td.get("features").reshape(n, -1)
        buffers = {"features": phi.new_zeros(n, T, phi.shape[-1]),
                   ("next", "reward"): torch.zeros(n, T, 1, dtype=self.reward_dtype),
                   ("next", "done"): torch.zeros(n, T, 1, dtype=torch.bool)}
        if observation is not None:
            buffers["observation"] = observation.new_zeros(n, T, observation.shape[-1])
        ended = torch.arange(n) >= real  # padded rows never hold the pass up
        for t in range(T):
            buffers["features"][:, t] = phi
            if observation is not None:
                buffers["observation"][:, t] = observation
            a = act(phi)
            ob, reward, terminated, truncated, _ = self.vec.step(a.reshape(self.action_shape).to(self.action_dtype).numpy())
            done = torch.from_numpy(terminated | truncated).reshape(n, 1)
            if count is not None:
                count = count + 1
                if self.limit is not None:
                    done = done | (count >= self.limit)
                count = torch.where(done, torch.zeros_like(count), count)
            buffers[("next", "reward")][:, t] = torch.as_tensor(reward).reshape(n, 1).to(self.reward_dtype)
            buffers[("next", "done")][:, t] = done
            ended |= done.reshape(n)
            if bool(ended.all()):
                break
            if observation is not None:  # a copy that ended was reset in this step: ob is its new start
                observation = torch.tensor(ob).reshape(n, -1).to(self.obs_dtype)
            phi = self.features(observation, count)
        return buffers
