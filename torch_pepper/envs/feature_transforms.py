"""TorchRL transforms that write the policy's ``"features"`` on any env.

- :class:`TimeFeatures`: Gaussian time features of the step count (torchrl's ``StepCounter``),
  the thesis's movement-primitive policy ``a_t = Theta phi(t)``: open loop.
- :class:`ObservationFeatures`: ``[normalised observation, 1]``, a linear feedback policy
  ``a_t = Theta [s_t, 1]`` (the setting in which Mania et al. 2018 solved MuJoCo locomotion by
  random search), with normalisation statistics that stay frozen while rollouts are played
  and are updated between iterations (:meth:`ObservationFeatures.update`).
- :func:`feature_transform`: ``"time"``, ``"observation"`` or ``"time+observation"`` (both,
  concatenated by torchrl's ``CatTensors``: a movement plus a linear reaction to the state).

Each writes ``"features"`` (``(*batch, p)``) with a declared spec, so a wrapped env passes
torchrl's ``check_env_specs``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import CatTensors, Compose, EnvBase, StepCounter, Transform, TransformedEnv

from ..modules.time_features import GaussianTimeFeatures
from ..names import FEATURE_KINDS

__all__ = ["FEATURE_KINDS", "ObservationFeatures", "RunningMoments", "TimeFeatures", "feature_transform",
           "find_transform", "flat_observations", "observation_features", "with_features"]

FEATURES_KEY = "features"


def _features_spec(spec: Composite, key: NestedKey, dim: int, dtype: torch.dtype) -> Composite:
    spec[key] = Unbounded(shape=(*spec.shape, dim), dtype=dtype, device=spec.device)
    return spec


class TimeFeatures(Transform):
    """``"features"`` = ``p`` Gaussian time features of the step (thesis Fig. 4.2).

    Reads ``"step_count"`` (torchrl's ``StepCounter``: steps taken since the reset, 0 at the
    first observation) and writes ``phi(step_count + 1)`` of
    :class:`~torch_pepper.GaussianTimeFeatures` (1-based steps, normalised to sum 1).

    Args:
        max_steps: ``T``, the episode length the features cover.
        num_features: ``p``; default ``min(T, 10)``.
        variance: of each Gaussian, in steps^2; default ``spacing^2 / 3``, the thesis arm's
            ratio (19 centres 3 steps apart, variance 3).
        in_key, out_key: the step count and the features.

    The centres are spread evenly over steps ``1..T`` (``spacing = (T - 1) / (p - 1)``).
    Put it after a ``StepCounter`` (:func:`feature_transform` does).

    >>> from torchrl.envs import PendulumEnv, TransformedEnv
    >>> env = TransformedEnv(PendulumEnv(), feature_transform("time", max_steps=20))
    >>> env.reset()["features"].shape
    torch.Size([10])
    """

    def __init__(
        self,
        max_steps: int,
        num_features: int | None = None,
        *,
        variance: float | None = None,
        in_key: NestedKey = "step_count",
        out_key: NestedKey = FEATURES_KEY,
    ) -> None:
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps T must be a whole number >= 1 (the episode length), got {max_steps!r}")
        p = min(max_steps, 10) if num_features is None else int(num_features)
        spacing = (max_steps - 1) / (p - 1) if p > 1 else 1.0
        spacing = spacing if spacing > 0 else 1.0
        variance = spacing**2 / 3.0 if variance is None else float(variance)
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.max_steps = max_steps
        self.basis = GaussianTimeFeatures(p, variance=variance, spacing=spacing, first=1.0)

    @property
    def num_features(self) -> int:
        return self.basis.num_features

    def _apply_transform(self, step_count: Tensor) -> Tensor:
        return self.basis(step_count.squeeze(-1) + 1)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return _features_spec(observation_spec, self.out_keys[0], self.num_features, self.basis.centres.dtype)


class RunningMoments(torch.nn.Module):
    """Running count, mean and sum of squared deviations of vectors, per group ``*L``
    (Chan et al.'s pairwise merge, so a batch is folded in at once and exactly).

    Buffers: ``count`` ``(*L,)``, ``mean`` ``(*L, o)``, ``m2`` ``(*L, o)``, float64.

    >>> m = RunningMoments(2)
    >>> m.update(torch.tensor([[1.0, 0.0], [3.0, 0.0]]))
    >>> m.mean.tolist(), m.std().tolist()
    ([2.0, 0.0], [1.0, 0.0])
    """

    count: Tensor
    mean: Tensor
    m2: Tensor

    def __init__(self, dim: int, groups: Sequence[int] = ()) -> None:
        super().__init__()
        groups = tuple(groups)
        self.register_buffer("count", torch.zeros(groups, dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(*groups, dim, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(*groups, dim, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: Tensor, mask: Tensor | None = None) -> None:
        """Fold in samples ``x`` ``(*L, N, o)`` (``mask`` ``(*L, N)``: the ones to count)."""
        x = x.to(torch.float64)
        w = torch.ones(x.shape[:-1], dtype=x.dtype) if mask is None else mask.to(x.dtype)
        x = torch.where(w.unsqueeze(-1) > 0, x, torch.zeros_like(x))  # padding may hold anything
        n = w.sum(-1)  # (*L,)
        if not torch.isfinite(x).all():
            raise ValueError("observations contain NaN or infinite values: the env produced them")
        mean_b = (w.unsqueeze(-1) * x).sum(-2) / n.clamp_min(1).unsqueeze(-1)
        m2_b = (w.unsqueeze(-1) * (x - mean_b.unsqueeze(-2)) ** 2).sum(-2)
        total = self.count + n
        delta = mean_b - self.mean
        share = (n / total.clamp_min(1)).unsqueeze(-1)
        self.m2.copy_(self.m2 + m2_b + delta**2 * (self.count * share.squeeze(-1)).unsqueeze(-1))
        self.mean.copy_(self.mean + delta * share)
        self.count.copy_(total)

    def std(self) -> Tensor:
        """``(*L, o)`` population standard deviation (0 before any sample)."""
        return (self.m2 / self.count.clamp_min(1).unsqueeze(-1)).sqrt()


class ObservationFeatures(Transform):
    """``"features"`` = ``[clip((s - loc) / scale), 1]``: feedback features of the observation.

    Args:
        in_keys: the observation entries to use, flattened and concatenated (default:
            ``"observation"`` if the env has it -- torchrl's name of the state; Gymnasium's
            info values such as ``"reward_ctrl"`` sit beside it -- else every floating-point
            entry of the env's observation spec, in its order).
        out_key: where the features go.
        bias: append the constant 1 (the policy's offset). Without it, a zero state gives a
            zero action and no exploration (PePPER's noise scales with ``|phi|``).
        clip: if given, the normalised values are clipped to ``[-clip, clip]``.

    The statistics ``loc``/``scale`` (buffers ``(o,)``, or per env batch element
    ``(*batch, o)`` through :meth:`set_statistics`; 0 and 1 at the start) change only through
    :meth:`update` or :meth:`set_statistics`, never while an episode is played: one
    iteration's rollouts are all judged under the same features, and the statistics of the
    states they visited are folded in between iterations, as Mania et al.'s ARS does. (That
    is why torchrl's own normalisation transforms are not used here: ``VecNorm`` updates its
    statistics at every step, so the features would change within an iteration, and
    ``ObservationNorm`` takes its statistics once, from random rollouts, before training.)
    A dimension whose spread is below ``1e-8`` gets ``scale = 1``. The buffers are part of
    the transform's ``state_dict``, so a checkpoint of the env keeps them.
    """

    loc: Tensor
    scale: Tensor

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_key: NestedKey = FEATURES_KEY,
        *,
        bias: bool = True,
        clip: float | None = None,
    ) -> None:
        if clip is not None and not (clip > 0 and math.isfinite(clip)):
            raise ValueError(f"clip must be a positive number (or None), got {clip!r}")
        super().__init__(in_keys=list(in_keys) if in_keys is not None else [], out_keys=[out_key])
        self._auto_keys = in_keys is None
        self.bias, self.clip = bool(bias), clip
        self.obs_dim = 0
        self.register_buffer("loc", torch.zeros(0))
        self.register_buffer("scale", torch.ones(0))
        self.moments: RunningMoments | None = None

    @property
    def num_features(self) -> int:
        return self.obs_dim + int(self.bias)

    def _setup(self, observation_spec: Composite) -> None:
        nb = len(observation_spec.shape)
        if self._auto_keys and "observation" in observation_spec.keys():
            self.in_keys = ["observation"]  # torchrl's name of the state (Gymnasium's info entries sit beside it)
        elif self._auto_keys:
            keys = [k for k, s in observation_spec.items(include_nested=True, leaves_only=True)
                    if s.dtype.is_floating_point and k != self.out_keys[0]]
            if not keys:
                raise ValueError("the env's observation spec has no floating-point entry to build features from; "
                                 "pass in_keys=[...]")
            self.in_keys = keys
        dim = 0
        for key in self.in_keys:
            if key not in observation_spec.keys(include_nested=True):
                raise KeyError(f"ObservationFeatures: the env has no observation {key!r}; it has "
                               f"{list(observation_spec.keys(include_nested=True, leaves_only=True))}")
            dim += math.prod(observation_spec[key].shape[nb:])
        if dim != self.obs_dim or self.moments is None:
            self.obs_dim = dim
            self.loc = torch.zeros(dim, device=observation_spec.device)
            self.scale = torch.ones(dim, device=observation_spec.device)
            self.moments = RunningMoments(dim)

    def observations(self, td: TensorDictBase) -> Tensor:
        """The flattened, concatenated raw observations of ``td`` (``[*S]``) -> ``(*S, o)``."""
        return flat_observations(td, self.in_keys)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.moments is None:  # the first reset can come before the specs were asked for
            self._setup(self.parent.observation_spec)
        obs = self.observations(next_tensordict)
        next_tensordict.set(self.out_keys[0], observation_features(obs, self.loc, self.scale, bias=self.bias,
                                                                   clip=self.clip))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._setup(observation_spec)
        dtype = observation_spec[self.in_keys[0]].dtype
        return _features_spec(observation_spec, self.out_keys[0], self.num_features, dtype)

    @torch.no_grad()
    def set_statistics(self, loc: Tensor, scale: Tensor) -> None:
        """Use ``loc``/``scale`` (``(o,)`` or ``(*batch, o)``) from now on."""
        if loc.shape[-1:] != (self.obs_dim,) or scale.shape != loc.shape:
            raise ValueError(f"loc and scale must both have shape (..., {self.obs_dim}); got "
                             f"{tuple(loc.shape)} and {tuple(scale.shape)}")
        if not (torch.isfinite(loc).all() and torch.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError("loc must be finite and scale finite and > 0")
        self.loc, self.scale = loc.to(self.loc.device), scale.to(self.scale.device)

    @torch.no_grad()
    def update(self, td: TensorDictBase, mask: Tensor | None = None) -> None:
        """Fold the observations of collected steps ``td`` (``[*S]``; ``mask`` ``(*S,)``: the
        valid ones, default all) into the running statistics, and use them from now on."""
        if self.moments is None:
            raise RuntimeError("ObservationFeatures.update: append the transform to an env first")
        obs = self.observations(td).reshape(-1, self.obs_dim)
        self.moments.update(obs, None if mask is None else mask.reshape(-1))
        loc, scale = statistics(self.moments)
        self.set_statistics(loc.to(self.loc.dtype), scale.to(self.loc.dtype))


def flat_observations(td: TensorDictBase, keys: Sequence[NestedKey]) -> Tensor:
    """The entries ``keys`` of ``td`` (``[*S]``), flattened and concatenated -> ``(*S, o)``."""
    parts = [td.get(k).reshape(*td.batch_size, -1) for k in keys]
    return parts[0] if len(parts) == 1 else torch.cat(parts, -1)


def observation_features(obs: Tensor, loc: Tensor, scale: Tensor, *, bias: bool = True,
                         clip: float | None = None) -> Tensor:
    """``[clip((obs - loc) / scale), 1]`` in ``obs``'s dtype: ``obs`` ``(*S, o)``, ``loc`` and
    ``scale`` ``(o,)`` or ``(*S, o)`` -> ``(*S, o + bias)``.

    >>> observation_features(torch.tensor([3.0]), torch.tensor([1.0]), torch.tensor([2.0])).tolist()
    [1.0, 1.0]
    """
    z = (obs - loc.to(obs.dtype)) / scale.to(obs.dtype)
    z = z if clip is None else z.clamp(-clip, clip)
    return torch.cat([z, torch.ones_like(z[..., :1])], -1) if bias else z


def statistics(moments: RunningMoments, floor: float = 1e-8) -> tuple[Tensor, Tensor]:
    """``loc``/``scale`` from running moments: the mean and the standard deviation, with
    ``scale = 1`` where the spread is below ``floor`` (a constant dimension stays 0)."""
    std = moments.std()
    return moments.mean, torch.where(std > floor, std, torch.ones_like(std))


def feature_transform(
    kind: str,
    *,
    max_steps: int | None = None,
    num_features: int | None = None,
    observation_keys: Sequence[NestedKey] | None = None,
) -> Compose:
    """The transforms that write ``"features"``: ``kind`` in :data:`FEATURE_KINDS`.

    ``"time"``: ``StepCounter(max_steps)`` and :class:`TimeFeatures`; ``"observation"``:
    :class:`ObservationFeatures` (and a ``StepCounter`` if ``max_steps`` is given, which then
    truncates the episodes); ``"time+observation"``: both, the observation part first, joined
    by torchrl's ``CatTensors`` into ``[phi(t), normalised s, 1]``.
    """
    if kind not in FEATURE_KINDS:
        raise ValueError(f"features must be one of {', '.join(FEATURE_KINDS)}, got {kind!r}")
    if "time" in kind and max_steps is None:
        raise ValueError("time features need max_steps (the episode length T they cover)")
    parts: list[Transform] = [] if max_steps is None else [StepCounter(max_steps=max_steps)]
    if kind == "time":
        parts.append(TimeFeatures(max_steps, num_features))
    elif kind == "observation":
        parts.append(ObservationFeatures(observation_keys))
    else:
        parts += [ObservationFeatures(observation_keys, out_key="observation_features"),
                  TimeFeatures(max_steps, num_features, out_key="time_features"),
                  CatTensors(["time_features", "observation_features"], out_key=FEATURES_KEY, del_keys=True,
                             sort=False)]
    return Compose(*parts)


def find_transform(env: EnvBase, kind: type) -> Transform | None:
    """The first transform of type ``kind`` in ``env``'s transforms (nested ``TransformedEnv``s
    and ``Compose``s searched, outermost first), or None."""
    while isinstance(env, TransformedEnv):
        stack = [env.transform]
        while stack:
            t = stack.pop(0)
            if isinstance(t, kind):
                return t
            if isinstance(t, Compose):
                stack[:0] = list(t.transforms)
        env = env.base_env
    return None


def with_features(env: EnvBase, kind: str, **kwargs) -> TransformedEnv:
    """``env`` with :func:`feature_transform` ``(kind, **kwargs)`` appended."""
    return TransformedEnv(env, feature_transform(kind, **kwargs), auto_unwrap=False)
