"""What a study is: :class:`StudySpec`, the settings a study is created with and checked
against each time it is opened, and what follows from them (the features ``phi`` ``(T, p)``,
the search, a rollout's trajectory ``Theta phi(t)``, the update's rollout data)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any

__all__ = ["DTYPES", "StudySpec"]

#: The search's floating dtype, by name.
DTYPES = ("float32", "float64")


def _whole(name: str, value: Any, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ValueError(f"{name} must be a whole number >= {least}, got {value!r}")


def _finite_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _bound(name: str, value: Any, d: int) -> tuple[float, ...] | None:
    """``value`` (None, a number, or ``d`` numbers) as ``d`` floats, or None."""
    if value is None:
        return None
    values = [value] * d if isinstance(value, (int, float)) and not isinstance(value, bool) else list(value)
    if len(values) != d or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v)
                                   for v in values):
        raise ValueError(f"{name} must be one number or {d} numbers (one per action dim), got {value!r}")
    return tuple(float(v) for v in values)


def _matrix(name: str, value: Any, rows: int, cols: int | None) -> tuple[tuple[float, ...], ...]:
    """``value`` as a ``rows x cols`` tuple of finite floats (any ``cols >= 1`` if None)."""
    try:
        m = tuple(tuple(float(x) for x in row) for row in value)
    except TypeError:
        raise ValueError(f"{name} must be a list of {rows} rows of numbers, got {value!r}") from None
    width = cols if cols is not None else (len(m[0]) if m else 0)
    if len(m) != rows or width < 1 or any(len(r) != width for r in m) or not all(
            math.isfinite(x) for r in m for x in r):
        raise ValueError(f"{name} must be {rows} x {cols or 'p'} finite numbers, got {len(m)} rows of "
                         f"{sorted({len(r) for r in m})} numbers")
    return m


@dataclass(frozen=True)
class StudySpec:
    """The settings of a study; every field is checked once, here.

    Attributes:
        action_dim: ``d``, the robot's action (joint) dims.
        steps: ``T``, the steps of an episode (rewards per rollout).
        bases: ``p`` of the thesis's Gaussian time features (centres ``first + spacing j``);
            None: ``ceil(T / spacing) + 1`` -- or the width of ``features``.
        features: a feature matrix of your own, ``T x p`` (then no time features): e.g.
            ``[[1.0]]`` for a black-box objective (``T = p = 1``, Theta is the point).
        feature_variance, feature_spacing, feature_first: of the time features (steps^2, steps, step).
        algo: a :data:`torch_pepper.search.REGISTRY` name.
        rollouts: ``H`` per iteration (an update once all ``H`` are told).
        elites: ``k`` (None: the algorithm's own default).
        init_variance: ``s0`` per parameter (rad^2 for joint angles).
        low, high: the action bounds, one number or ``d``; the trajectories handed out are
            clipped to them, and the update sees the clipped actions (what was played).
        seed: of every random draw of the search.
        latent_dim: PePPER's ``n`` (None: ``ceil(d / 2)``) or ``"auto"``.
        temperature: ``lambda`` of the reward transform ``exp(-lambda cost)`` of the EM
            algorithms' top-k weighting (None: rewards already >= 0).
        variance_floor: lower bound of every exploration variance.
        credit: ``"episode"`` or ``"features"`` (a step's reward depends on that step's
            action alone), as :class:`~torch_pepper.search.SearchSettings` says.
        mean0: the initial mean ``d x p`` (None: zeros, the start posture).
        dtype: the search's dtype, ``"float32"`` or ``"float64"``.

    >>> spec = StudySpec(action_dim=26, steps=5, bases=2, feature_variance=2.0, feature_spacing=4.0)
    >>> spec.phi().shape, spec.latent_dim, spec.algo
    (torch.Size([5, 2]), 13, 'pepper-adaptive')
    """

    action_dim: int
    steps: int
    bases: int | None = None
    features: tuple[tuple[float, ...], ...] | None = None
    feature_variance: float = 3.0
    feature_spacing: float = 3.0
    feature_first: float = 1.0
    algo: str = "pepper-adaptive"
    rollouts: int = 20
    elites: int | None = None
    init_variance: float = 0.01
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    seed: int = 0
    latent_dim: int | str | None = None
    temperature: float | None = None
    variance_floor: float = 1e-6
    credit: str = "episode"
    mean0: tuple[tuple[float, ...], ...] | None = None
    dtype: str = "float32"

    def __post_init__(self) -> None:
        from ..names import ALGORITHMS, missing_extra

        set_ = lambda k, v: object.__setattr__(self, k, v)
        _whole("action_dim d", self.action_dim, 1)
        _whole("steps T", self.steps, 1)
        _whole("rollouts H", self.rollouts, 1)
        _whole("seed", self.seed, 0)
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}; choose from {', '.join(ALGORITHMS)}")
        if missing_extra([self.algo]):
            raise ValueError(missing_extra([self.algo]))
        if self.elites is not None:
            _whole("elites k", self.elites, 1)
            if self.elites > self.rollouts:
                raise ValueError(f"elites k={self.elites} must be at most rollouts H={self.rollouts}")
        for name in ("init_variance", "variance_floor", "feature_variance", "feature_spacing"):
            _finite_positive(name, getattr(self, name))
        if self.temperature is not None:
            _finite_positive("temperature", self.temperature)
        if self.features is not None:
            set_("features", _matrix("features", self.features, self.steps, self.bases))
            set_("bases", len(self.features[0]))
        elif self.bases is None:
            set_("bases", math.ceil(self.steps / self.feature_spacing) + 1)
        _whole("bases p", self.bases, 1)
        if self.latent_dim is None:
            set_("latent_dim", math.ceil(self.action_dim / 2))
        elif self.latent_dim != "auto":
            _whole("latent_dim n", self.latent_dim, 1)
        if self.credit not in ("episode", "features"):
            raise ValueError(f"credit must be 'episode' or 'features', got {self.credit!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if self.mean0 is not None:
            set_("mean0", _matrix("mean0", self.mean0, self.action_dim, self.bases))
        set_("low", _bound("low", self.low, self.action_dim))
        set_("high", _bound("high", self.high, self.action_dim))
        if self.low and self.high and any(lo > hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"low {self.low} exceeds high {self.high} in some action dim; give low <= high")

    # ---------------------------------------------------------------- records
    def to_dict(self) -> dict:
        """The spec as JSON-able values (lists for the matrices), as the storage keeps it."""
        d = asdict(self)
        for k in ("features", "mean0", "low", "high"):
            if d[k] is not None:
                d[k] = [list(r) for r in d[k]] if k in ("features", "mean0") else list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> StudySpec:
        """The inverse of :meth:`to_dict`; a ValueError names unknown keys."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown study setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**d)

    def differences(self, other: StudySpec) -> list[str]:
        """``"key: this vs other"`` for every setting that differs."""
        a, b = self.to_dict(), other.to_dict()
        return [f"{k}: {json.dumps(a[k])} vs {json.dumps(b[k])}" for k in a if a[k] != b[k]]

    # ---------------------------------------------------------------- tensors
    @property
    def torch_dtype(self):
        import torch

        return getattr(torch, self.dtype)

    def phi(self):
        """``(T, p)``: the features of the steps ``t = 1..T``, in the search's dtype."""
        import torch

        from ..modules.time_features import GaussianTimeFeatures

        if self.features is not None:
            return torch.tensor(self.features, dtype=self.torch_dtype)
        f = GaussianTimeFeatures(self.bases, variance=self.feature_variance, spacing=self.feature_spacing,
                                 first=self.feature_first).to(dtype=self.torch_dtype)
        return f(torch.arange(1, self.steps + 1).to(self.torch_dtype))

    def actions(self, theta):
        """``theta`` ``(*S, d, p)`` -> the trajectories ``Theta phi(t)`` ``(*S, T, d)``,
        clipped to ``low``/``high`` (subnormal features are flushed to 0 in the product, as
        the arm simulator does: below float resolution, and far faster)."""
        import torch

        phi = self.phi()
        phi = torch.where(phi.abs() < torch.finfo(phi.dtype).tiny, torch.zeros_like(phi), phi)
        a = torch.matmul(phi, theta.to(phi.dtype).transpose(-1, -2))  # (*S, T, d)
        if self.low is not None:
            a = torch.maximum(a, torch.tensor(self.low, dtype=a.dtype))
        if self.high is not None:
            a = torch.minimum(a, torch.tensor(self.high, dtype=a.dtype))
        return a

    def build_search(self):
        """The search of ``algo`` with these settings: one learner, batch ``(1,)``."""
        import torch

        from ..search import REGISTRY, SearchSettings

        mean0 = None if self.mean0 is None else torch.tensor(self.mean0, dtype=self.torch_dtype).unsqueeze(0)
        settings = SearchSettings(action_dim=self.action_dim, feature_dim=self.bases, batch_shape=(1,),
                                  rollouts=self.rollouts, elites=self.elites, init_variance=self.init_variance,
                                  mean0=mean0, seed=self.seed, dtype=self.torch_dtype)
        entry = REGISTRY[self.algo]  # each algorithm takes the options it declares, as in a run
        options = dict(latent_dim=self.latent_dim, temperature=self.temperature, variance_floor=self.variance_floor,
                       credit=self.credit)
        return entry.build(settings, entry.options_from(options))

    def rollout_data(self, theta, rewards):
        """The update's TensorDict ``[1, H, T]`` from ``theta`` ``(H, d, p)`` and the told
        ``rewards`` ``(H, T)``: ``"features"``, ``"action"`` (the clipped trajectories),
        ``("next", "reward")``, ``("next", "done")`` (at step T), ``("exploration", "theta")``."""
        import torch
        from tensordict import TensorDict

        H, T = theta.shape[0], self.steps
        theta = theta.to(self.torch_dtype).unsqueeze(0)  # (1, H, d, p)
        done = torch.zeros(1, H, T, 1, dtype=torch.bool)
        done[..., -1, :] = True
        return TensorDict({
            "features": self.phi().expand(1, H, T, self.bases),
            "action": self.actions(theta),
            ("next", "reward"): rewards.to(self.torch_dtype).reshape(1, H, T, 1),
            ("next", "done"): done,
            ("next", "terminated"): done.clone(),
            ("exploration", "theta"): theta.unsqueeze(-3).expand(1, H, T, *theta.shape[-2:]),
        }, batch_size=(1, H, T))
