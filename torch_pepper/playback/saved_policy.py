"""A run's saved mean policy as a TorchRL actor: :func:`load_policy` and :class:`MeanPolicyActor`.

:func:`torch_pepper.train` (and ``torch-pepper gym``) writes ``policies.pt`` into its run
folder: per algorithm, the final mean policies ``Theta`` ``(trials, d, p)`` with what their
features need (the kind, ``T``, the time features' count, the observation entries and each
trial's statistics) and the action's shape, dtype and bounds. :func:`load_policy` turns one
trial's entry into an actor that computes the features itself, so it runs on the env the
run used, without the feature transforms: ``env.rollout(T, load_policy("runs/gym/Pendulum-v1"))``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from ..envs.feature_transforms import TimeFeatures, flat_observations, observation_features

__all__ = ["POLICIES_FILE", "STEP_KEY", "MeanPolicyActor", "load_policy"]

#: The file of a run folder that holds the final mean policies.
POLICIES_FILE = "policies.pt"

#: Where :class:`MeanPolicyActor` with time features counts the steps of an episode: the
#: entry it writes is carried to the next step by ``env.rollout`` and is absent after a reset.
STEP_KEY = "policy_step"

#: The entries of a ``policies.pt`` policy that :class:`MeanPolicyActor` is built from.
_LAYOUT = ("mean", "features", "max_steps", "num_features", "observation_keys", "loc", "scale", "action_shape",
           "action_dtype", "bounds", "env", "final_seeds")


class MeanPolicyActor(TensorDictModuleBase):
    """The linear policy ``a_t = Theta phi_t`` of raw env observations: a TorchRL actor.

    Computes the features as :func:`torch_pepper.train`'s transforms did -- the time
    features of the step (counted under :data:`STEP_KEY`, 0 after a reset), the normalised
    observations with their frozen statistics and the constant 1 -- and writes ``"action"``
    clipped to the env's bounds, in the env's action dtype, as the run played it.

    Args:
        theta: ``(d, p)``, the mean policy.
        features: ``"time"``, ``"observation"`` or ``"time+observation"``.
        max_steps, num_features: ``T`` and ``p_time`` of the time features (ignored without them).
        observation_keys: the observation entries the features read (without observation features: ``()``).
        loc, scale: ``(o,)``, the observation statistics (None without observation features).
        action_shape: one env row's action shape (``()`` for a scalar action, ``(d,)`` usually).
        action_dtype: the env's action dtype.
        bounds: ``(low, high)``, each ``(d,)``, or None for unbounded actions.
        env: the name of the env the run used (its Gymnasium id, or its class name).
        seed: the seed of the run's final evaluation episode of this policy (None: unknown).
        trial: which of the run's trials the policy is (None: unknown).

    Attributes ``max_steps`` (``T``, the run's episode length), ``env``, ``seed`` and ``trial``
    keep those arguments.

    ``forward(td)``: ``td`` ``[*S]`` with the observation entries -> ``td`` with ``"action"``
    ``(*S, *action_shape)`` (and :data:`STEP_KEY` ``(*S, 1)`` with time features).
    """

    def __init__(self, theta: Tensor, *, features: str, max_steps: int | None, num_features: int | None,
                 observation_keys: Sequence[NestedKey], loc: Tensor | None, scale: Tensor | None,
                 action_shape: Sequence[int], action_dtype: torch.dtype,
                 bounds: tuple[Tensor, Tensor] | None, env: str | None = None, seed: int | None = None,
                 trial: int | None = None) -> None:
        super().__init__()
        self.features, self.max_steps, self.env, self.seed, self.trial = features, max_steps, env, seed, trial
        self.time = TimeFeatures(max_steps, num_features).basis if "time" in features else None
        self.observation_keys = list(observation_keys) if "observation" in features else []
        self.in_keys = self.observation_keys + ([STEP_KEY] if self.time is not None else [])
        self.out_keys = ["action"] + ([STEP_KEY] if self.time is not None else [])
        self.register_buffer("theta", theta.to(torch.float64))  # (d, p)
        self.register_buffer("loc", None if loc is None else loc.to(torch.float64))  # (o,)
        self.register_buffer("scale", None if scale is None else scale.to(torch.float64))  # (o,)
        self.bounds = None if bounds is None else tuple(b.to(torch.float64) for b in bounds)
        self.action_shape, self.action_dtype = tuple(action_shape), action_dtype

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        S = tuple(tensordict.batch_size)
        parts = []  # the order of train's features: time, then the observation's
        if self.time is not None:
            step = tensordict.get(STEP_KEY, None)
            step = torch.zeros((*S, 1), dtype=torch.long) if step is None else step  # (*S, 1)
            parts.append(self.time(step.squeeze(-1) + 1))
            tensordict.set(STEP_KEY, step + 1)
        if self.observation_keys:
            parts.append(observation_features(flat_observations(tensordict, self.observation_keys), self.loc,
                                              self.scale))
        phi = torch.cat([x.to(torch.float64) for x in parts], -1).reshape(-1, self.theta.shape[-1], 1)  # (N, p, 1)
        a = (self.theta.expand(phi.shape[0], *self.theta.shape) @ phi).squeeze(-1)  # (N, d)
        if self.bounds is not None:
            a = torch.minimum(torch.maximum(a, self.bounds[0]), self.bounds[1])
        tensordict.set("action", a.reshape(*S, *self.action_shape).to(self.action_dtype))
        return tensordict


def _best_trial(folder: Path, algorithm: str) -> int:
    """The trial with the highest final return in ``folder/results.json``."""
    path = folder / "results.json"
    try:
        returns = json.loads(path.read_text())["algorithms"][algorithm]["final"]["return"]
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{path} gives no final returns of {algorithm} to pick the best trial by "
                         f"({type(exc).__name__}); pass trial=") from None
    return max(range(len(returns)), key=lambda b: float("-inf") if returns[b] is None else returns[b])


def load_policy(path: str | Path, algorithm: str | None = None, *, trial: int | None = None) -> MeanPolicyActor:
    """The final mean policy of a :func:`torch_pepper.train` run as a TorchRL actor.

    Args:
        path: the run folder (``out``), or its ``policies.pt``.
        algorithm: one of the run's algorithms; None: its only (or first) one.
        trial: which trial's policy; None: the one with the best final return (``results.json``).

    Returns:
        a :class:`MeanPolicyActor` for ``env.rollout(T, actor)`` on the env the run used; its
        ``seed`` is the one its final evaluation episode had (``policies.pt``'s
        ``final_seeds``), so that a one-copy ``GymFactory`` env seeded with it replays that
        episode.

    Raises:
        ValueError: no ``policies.pt`` at ``path``, one written before the policies kept their
            feature layout, an algorithm the run did not train, or a trial it did not have.

    >>> load_policy("no/such/run")
    Traceback (most recent call last):
    ...
    ValueError: no/such/run holds no saved policy (policies.pt): train with out=... (torch-pepper gym writes one)
    """
    path = Path(path)
    file = path / POLICIES_FILE if path.is_dir() or path.suffix != ".pt" else path
    if not file.is_file():
        raise ValueError(f"{path} holds no saved policy ({POLICIES_FILE}): train with out=... "
                         "(torch-pepper gym writes one)")
    policies = torch.load(file, weights_only=False)
    if not policies:
        raise ValueError(f"{file} holds no policy: its run ended before its first update")
    algorithm = next(iter(policies)) if algorithm is None else algorithm
    if algorithm not in policies:
        raise ValueError(f"{file} holds no policy of {algorithm!r}; choose from {', '.join(policies)}")
    entry = policies[algorithm]
    missing = [k for k in _LAYOUT if k not in entry]
    if missing:
        raise ValueError(f"{file} lacks {', '.join(missing)} (written by an earlier torch_pepper): rerun the "
                         "training to save a policy that can be loaded")
    trials = entry["mean"].shape[0]
    trial = _best_trial(file.parent, algorithm) if trial is None else trial
    if isinstance(trial, bool) or not isinstance(trial, int) or not 0 <= trial < trials:
        raise ValueError(f"trial must be a whole number from 0 to {trials - 1}, got {trial!r}")
    per_trial = lambda x: None if x is None else x[trial]  # noqa: E731
    return MeanPolicyActor(
        entry["mean"][trial], features=entry["features"], max_steps=entry["max_steps"],
        num_features=entry["num_features"], observation_keys=entry["observation_keys"] or (),
        loc=per_trial(entry["loc"]), scale=per_trial(entry["scale"]), action_shape=entry["action_shape"],
        action_dtype=entry["action_dtype"], bounds=entry["bounds"], env=entry["env"],
        seed=entry["final_seeds"][trial], trial=trial)
