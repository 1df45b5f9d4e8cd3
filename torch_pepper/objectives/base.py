"""The part the EM losses share: key names, input checks, weights and elite selection
(:meth:`_EMLoss.prepare`), and the memory of the batch ``em_step`` consumed."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from .. import functional as F
from ..names import SPACES
from ..functional.pepper import excited_features
from ..functional.rewards import check_episode_starts
from ..modules.policies import THETA_KEY
from .weighting import make_weighting

__all__ = ["EMBatch", "in_parameter_space"]


@dataclass
class EMBatch:
    """The selected rollouts of a batch, flattened to samples (``N = k T``).

    ``a``: ``(*B, N, d)``; ``phi``: ``(*B, N, p)``; ``Q``: ``(*B, N)`` each sample's weight
    (its reward-to-go under top-k, its REPS weight under REPS; 0 on masked steps);
    ``rollout_weight``: ``(*B, k)`` each selected rollout's weight (PoWER's ``R_h`` in 2.17:
    its total return ``Q_1`` under top-k -- in the safe power-of-two scale of
    :func:`~torch_pepper.functional.reward_scale` -- its REPS weight under REPS);
    ``theta``: ``(*B, k, d, p)`` or None; ``returns``: ``(*B, H)`` every rollout's total
    return (after the reward transform; signed under REPS), for diagnostics; ``idx``:
    ``(*B, k)`` the selected rollouts' rows in the batch.
    :meth:`excited`: ``(*B, p)`` the features the weighted samples excite.
    """

    a: Tensor
    phi: Tensor
    Q: Tensor
    rollout_weight: Tensor
    theta: Tensor | None
    returns: Tensor
    idx: Tensor
    _excited: Tensor | None = field(default=None, repr=False, compare=False)

    def excited(self) -> Tensor:
        """``(*B, p)`` bool: the feature axes the weighted, valid samples excite
        (:func:`~torch_pepper.functional.pepper.excited_features`); the others keep their old
        mean and, for PoWER's per-parameter covariances, their old exploration."""
        if self._excited is None:
            self._excited = excited_features(self.phi, self.Q)
        return self._excited

    def same_content(self, other: EMBatch) -> bool:
        """Whether ``other`` holds exactly the same samples and weights (a clone does)."""
        if (self.theta is None) != (other.theta is None):
            return False
        pairs = [(self.a, other.a), (self.phi, other.phi), (self.Q, other.Q),
                 (self.rollout_weight, other.rollout_weight)]
        if self.theta is not None:
            pairs.append((self.theta, other.theta))
        return all(x.shape == y.shape and torch.equal(x, y) for x, y in pairs)


def in_parameter_space(batch: EMBatch) -> EMBatch:
    """``batch`` with the columns of its rollouts' ``Theta`` as the samples (``space="parameter"``).

    In action space (the thesis's, ``space="action"``) every valid step is a sample ``a_t = Theta_h phi_t``, weighted by ``Q`` and
    scaled by ``|phi_t|^2``; the mean update (3.16) is then a *matrix*-weighted average of the
    rollouts' ``Theta_h``, each weighted by ``sum_t Q phi_t phi_t^T / |phi_t|^2``. With the
    thesis's time features every rollout has the same ``phi_t``, so that is a weighted average.
    With features that differ from rollout to rollout (observations: every rollout visits its
    own states), the matrices differ and the average can leave the cloud of the ``Theta_h``
    drawn; the parameter-space form avoids it.

    In parameter space the samples are the columns of the recorded ``Theta_h`` (each
    ``~ N(M_j, W W^T + D)`` under PePPER's model, 3.24): the same closed-form updates run on
    ``a = Theta_h e_j`` with the unit features ``phi = e_j`` (``|phi|^2 = 1``), every column
    weighted by its rollout's weight ``R_h`` (the top-k return ``Q_1`` or the REPS weight). The
    mean is then ``sum_h R_h Theta_h / sum_h R_h`` and ``W``, ``D`` the weighted PPCA of the
    columns' deviations: episode-based EM, as PoWER's episodic form, CMA-ES and PI^BB average
    parameters.

    ``a``: ``(*B, k p, d)`` the columns ``Theta_h e_j``; ``phi``: ``(*B, k p, p)`` the unit
    vectors ``e_j``; ``Q``: ``(*B, k p)`` the rollout weights ``R_h``, repeated per column.
    ``rollout_weight``, ``theta``, ``returns`` and ``idx`` are kept.
    """
    theta = batch.theta  # (*B, k, d, p)
    *lead, k, d, p = theta.shape
    a = theta.transpose(-1, -2).reshape(*lead, k * p, d)
    eye = torch.eye(p, dtype=theta.dtype, device=theta.device)
    phi = eye.expand(*lead, k, p, p).reshape(*lead, k * p, p)
    Q = batch.rollout_weight.to(theta.dtype).unsqueeze(-1).expand(*lead, k, p).reshape(*lead, k * p)
    return EMBatch(a=a, phi=phi, Q=Q, rollout_weight=batch.rollout_weight, theta=theta, returns=batch.returns,
                   idx=batch.idx)


def _all_finite(x: Tensor) -> bool:
    """``isfinite(x).all()``, fast: a finite sum has no NaN or inf in it (either would
    propagate); only when the sum is not finite (which a mere overflow also gives) are the
    extremes looked at. (``torch.isfinite`` builds a full bool tensor: ~10x slower here.)"""
    if x.numel() == 0 or bool(torch.isfinite(x.sum())):
        return True
    lo, hi = torch.aminmax(x)
    return bool(torch.isfinite(lo) & torch.isfinite(hi))


def _check_finite(x: Tensor, key, valid: Tensor | None = None) -> None:
    """Raise a ``ValueError`` naming ``key`` unless ``x`` is finite on the ``valid`` steps
    (``x``: ``(*S, m)``, ``valid``: ``(*S,)`` bool; all steps if None)."""
    if valid is not None and not bool(valid.all()):
        x = x[valid]  # steps after an episode's end are padding and may hold anything
    if not _all_finite(x):
        raise ValueError(f"{key!r} contains NaN or infinite values: the rollout data is broken "
                         "(check the environment and the policy that produced it)")


class _EMLoss(LossModule):
    """Shared part of the EM losses: key names, validation, weights and elite selection.

    Args:
        policy: the policy to update.
        elites: ``k >= 1``, how many of the ``H`` rollouts (best total return) the update
            uses; ``None`` = all.
        temperature: if given (``> 0``), ``lambda`` of the exponential transform (2.13): the
            rewards in the batch are signed (minus a cost) and become
            ``exp(lambda (r - max r))``, in log space
            (:func:`torch_pepper.functional.exp_reward`). ``None``: the rewards are already
            improper probabilities (``>= 0``) and are used as they are.
        variance_floor: lower bound (rad^2, ``>= 0``) of every exploration variance after an update.
        weighting: ``"topk"`` (the thesis: the ``k`` best rollouts, weighted by their
            reward-to-go ``Q_t``) or ``"reps"`` (episode-based REPS: every kept rollout
            weighted by ``exp(R_h / eta)``, ``eta`` from the dual of ``KL <= epsilon``,
            :func:`torch_pepper.functional.reps_temperature`; rewards may be signed).
        epsilon: the REPS KL bound (only with ``weighting="reps"``).
        credit: what REPS weighs (only with ``weighting="reps"``): ``"episode"`` (default):
            every step of rollout ``h`` carries the weight of its return ``R_h``;
            ``"features"`` (beyond the thesis, for tasks without dynamics, where the reward
            at a step depends on that step's action alone): each step ``t`` is its own REPS
            problem over the rollouts, with credit ``sum_s cos(phi_s, phi_t) r_s``
            (:func:`~torch_pepper.functional.feature_credit`), its weights normalised to sum
            1 at every step; a rollout's weight ``R_h`` (for diagnostics and PoWER's
            covariances) is then the sum of its steps' weights.
        space: ``"action"`` (the thesis's: every valid step's action is a sample) or
            ``"parameter"`` (the columns of each selected rollout's ``("exploration", "theta")``
            are the samples, weighted by the rollout's weight: for features that differ
            between rollouts, e.g. observations; see :func:`in_parameter_space`).
        The strings are turned into a :class:`~torch_pepper.objectives.weighting.RolloutWeighting`
        once, here (:attr:`weighting`).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the losses read; change them with ``loss.set_keys(...)``."""

        features: NestedKey = "features"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        theta: NestedKey = THETA_KEY
        mask: NestedKey = "mask"
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy,
        *,
        elites: int | None = None,
        temperature: float | None = None,
        variance_floor: float = 1e-6,
        weighting: str = "topk",
        epsilon: float = 1.0,
        credit: str = "episode",
        space: str = "action",
    ) -> None:
        super().__init__()
        if space not in SPACES:
            raise ValueError(f"space must be one of {', '.join(SPACES)}, got {space!r}")
        self.space = space
        if elites is not None and (isinstance(elites, bool) or int(elites) != elites or elites < 1):
            raise ValueError(f"elites k must be a whole number >= 1 (or None for all rollouts), got {elites!r}")
        if temperature is not None and not (temperature > 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature (lambda of exp(lambda * reward)) must be a positive number, got {temperature}")
        if not (variance_floor >= 0 and math.isfinite(variance_floor)):
            raise ValueError(f"variance_floor must be a number >= 0 (rad^2), got {variance_floor}")
        self.weighting = make_weighting(weighting, temperature=temperature, epsilon=epsilon, credit=credit)
        self.policy = policy
        self.elites = None if elites is None else int(elites)
        self.temperature = temperature
        self.variance_floor = float(variance_floor)
        self._reference: tuple[EMBatch, tuple[Tensor, ...]] | None = None  # (consumed batch, E-step parameters)

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator in EM
        pass

    @property
    def _nb(self) -> int:
        return len(self.policy.batch_shape)

    def _require(self, td: TensorDictBase, key) -> Tensor:
        if key not in td.keys(include_nested=True):
            raise KeyError(f"the rollout batch has no {key!r} entry: EM needs 'features', 'action' and "
                           "('next', 'reward') for every step (see the loss's tensor_keys / set_keys)")
        return td.get(key)

    def _check_episode_starts(self, td: TensorDictBase, done: Tensor | None) -> None:
        """Refuse rows that do not start an episode, and rows holding several whole episodes."""
        keys = self.tensor_keys
        shape = td.batch_size
        is_init = td.get(keys.is_init, None)
        if is_init is not None:
            is_init = is_init.reshape(shape).to(torch.bool)
            check_episode_starts(is_init, keys.is_init)
        if done is None:
            return
        done = done.reshape(shape).to(torch.bool)
        if not bool((done.sum(-1) > 1).any()):  # one done per row at most: one episode
            return
        after = (done.cumsum(-1) - done.to(torch.long)) > 0  # the steps after the row's first done
        if is_init is not None:
            starts = (is_init & after).to(torch.long).cumsum(-1) > 0  # in a later episode
            several = (starts & done).any(-1)
        else:  # without is_init: a step that is not done after the first end, then a done
            resumed = (after & ~done).to(torch.long).cumsum(-1) > 0
            several = (resumed & done).any(-1)
        if bool(several.any()):
            raise ValueError(
                f"{int(several.sum())} of {several.numel()} rows of the batch hold more than one "
                "complete episode (an episode ended by done, then another one also ended by done): "
                "EM takes one episode per row (the steps after the first done are masked). Split the "
                "batch into one episode per row with torch_pepper.rollouts.episode_split.split_episodes(td); a "
                "collector with reset_at_each_iter=True and frames_per_batch = the env's batch numel "
                "x T gives one episode per row when episodes do not end early"
            )

    def prepare(self, td: TensorDictBase) -> EMBatch:
        """Validate a rollout batch ``[*B, H, T]`` and select its ``k`` best rollouts.

        Each row ``[h, :]`` must be one episode from its first step: with ``"is_init"`` in the
        batch, every row must have it True at step 0. The steps after the first
        ``("next", "done")`` of a row are masked out (a collector's auto-reset remainder of
        an episode that ended early); a row with a second complete episode is refused
        (:func:`torch_pepper.rollouts.episode_split.split_episodes` makes one row per episode). Actions,
        features, rewards and ``Theta`` are cast to the policy's dtype and device (a float64
        policy learns from float32 data at float64 precision; matching data is used as it is).
        """
        keys, pol, nb = self.tensor_keys, self.policy, self._nb
        if td.batch_dims != nb + 2 or tuple(td.batch_size[:nb]) != tuple(pol.batch_shape):
            raise ValueError(
                f"rollout batch has batch size {tuple(td.batch_size)}; expected "
                f"[*B, H, T] with *B = the policy's batch shape {tuple(pol.batch_shape)}"
            )
        H, T = td.batch_size[nb], td.batch_size[nb + 1]
        dtype, device = pol.M.dtype, pol.M.device
        cast = lambda x: x.to(dtype=dtype, device=device)  # noqa: E731  (a no-op when they match)
        a, phi = self._require(td, keys.action), self._require(td, keys.features)
        if a.shape[-1] != pol.action_dim or a.dim() != nb + 3:
            raise ValueError(f"action has shape {tuple(a.shape)}; expected [*B, H, T, d={pol.action_dim}]")
        if phi.shape[-1] != pol.feature_dim or phi.dim() != nb + 3:
            raise ValueError(f"features have shape {tuple(phi.shape)}; expected [*B, H, T, p={pol.feature_dim}]")
        a, phi = cast(a), cast(phi)
        r = self._require(td, keys.reward)
        if r.numel() != td.numel():
            raise ValueError(f"reward must hold one value per step [*B, H, T, 1]; got {tuple(r.shape)}")
        r = cast(r.reshape(td.batch_size))
        done = td.get(keys.done, None)
        self._check_episode_starts(td, done)
        mask = torch.ones_like(r, dtype=torch.bool) if done is None else F.valid_mask(done.reshape(r.shape).to(device))
        if keys.mask in td.keys(True):
            mask = mask & td.get(keys.mask).reshape(r.shape).to(device)
        _check_finite(a, keys.action, mask)
        _check_finite(phi, keys.features, mask)
        theta = td.get(keys.theta, None)
        if theta is not None:
            if tuple(theta.shape) != (*td.batch_size, pol.action_dim, pol.feature_dim):
                raise ValueError(f"{keys.theta!r} has shape {tuple(theta.shape)}; expected "
                                 f"[*B, H, T, d={pol.action_dim}, p={pol.feature_dim}]")
            theta = cast(theta[..., 0, :, :])  # held for the episode: its first step's
            _check_finite(theta, keys.theta)
        k = H if self.elites is None else self.elites
        if k > H:
            raise ValueError(f"elites k={k} is more than the {H} rollouts in the batch: "
                             "lower elites, or collect more rollouts per batch")
        w = self.weighting(r, phi, mask, k, nb)
        pick = lambda x: F.gather_rollouts(x, w.idx, nb)  # noqa: E731
        flat = lambda x: x.reshape(*x.shape[:nb], k * T, *x.shape[nb + 2 :])  # noqa: E731
        batch = EMBatch(a=flat(pick(a)), phi=flat(pick(phi)), Q=flat(w.Q), rollout_weight=w.rollout_weight,
                        theta=None if theta is None else pick(theta), returns=w.returns, idx=w.idx)
        if self.space == "parameter":
            self._require_theta(batch)
            batch = in_parameter_space(batch)
        return batch

    def _exploration(self, batch: EMBatch, M_ref: Tensor) -> Tensor:
        """``e_h = Theta_h - M_ref`` of the selected rollouts, ``(*B, k, d, p)``."""
        return self._require_theta(batch) - M_ref.unsqueeze(-3)

    def _require_theta(self, batch: EMBatch) -> Tensor:
        if batch.theta is None:
            raise KeyError(f"the rollout batch has no {self.tensor_keys.theta!r} entry: this update needs "
                           "each rollout's exploration (wrap the env with torch_pepper.envs.episodic_exploration)")
        return batch.theta

    def _check_update(self, **new: Tensor | None) -> None:
        """Refuse to write non-finite values (the parameters stay as they were)."""
        for name, x in new.items():
            if x is not None and not torch.isfinite(x).all():
                raise RuntimeError(f"the EM update gave non-finite values for {name}; the parameters "
                                   "were left unchanged (check the rewards' scale and the variance floor)")

    def _diagnostics(self, batch: EMBatch) -> dict[str, Tensor]:
        return {
            "ess": F.effective_sample_size(batch.rollout_weight).detach(),
            "return_mean": batch.returns.mean(-1).detach(),
            "exploration_variance": self.exploration_variance().detach(),
        }

    def _remember(self, batch: EMBatch, params: tuple[Tensor, ...]) -> None:
        self._reference = (batch, tuple(x.detach().clone() for x in params))

    def _reference_for(self, batch: EMBatch) -> tuple[Tensor, ...] | None:
        """The parameters that drew ``batch`` if ``em_step`` already consumed a batch with the
        same content (the batch itself or a copy of it), else None."""
        if self._reference is not None and self._reference[0].same_content(batch):
            return self._reference[1]
        return None

    def exploration_variance(self) -> Tensor:
        """Mean variance per parameter of the current exploration, ``(*B,)``."""
        raise NotImplementedError
