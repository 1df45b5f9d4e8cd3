"""The NAO task's model: joints, episode length, features, theta -> actions, the scripted lift.

No physics here (no pybullet): what a policy's parameters mean as joint commands.
"""

from __future__ import annotations

from functools import lru_cache

import torch

from torch_pepper.modules.time_features import GaussianTimeFeatures

from .urdf import JOINT_NAMES

__all__ = [
    "IGNORED_ACTION_DIM",
    "JOINT_NAMES",
    "L_HIP_YAW_PITCH",
    "NUM_FEATURES",
    "NUM_STEPS",
    "actions_from_theta",
    "nao_features",
    "scripted_lift_actions",
    "scripted_lift_theta",
]

NUM_STEPS = 5
"""T: movement steps per episode."""
NUM_FEATURES = 2
"""p: Gaussian time features (centres on the first and the last step)."""
IGNORED_ACTION_DIM = JOINT_NAMES.index("RHipYawPitch")
"""Action index whose value is ignored (RHipYawPitch follows LHipYawPitch)."""
L_HIP_YAW_PITCH = JOINT_NAMES.index("LHipYawPitch")
"""Action index of the hip-yaw-pitch motor both hips share."""


def nao_features() -> GaussianTimeFeatures:
    """The NAO task's 2 features over steps 1..5 (centres 1 and 5, variance 2)."""
    return GaussianTimeFeatures(NUM_FEATURES, variance=2.0, spacing=4.0, first=1.0)


@lru_cache(maxsize=8)
def _step_features(dtype: torch.dtype) -> torch.Tensor:
    return nao_features()(torch.arange(1, NUM_STEPS + 1)).to(dtype)  # (T, p)


def actions_from_theta(theta: torch.Tensor) -> torch.Tensor:
    """The per-step joint offsets of whole episodes, ``a_t = theta @ phi_t`` (Eq. 3.4).

    ``theta``: ``(*batch, 26, p)`` -> ``(*batch, T, 26)`` in ``theta``'s dtype. The one
    routine the env, the worker pool and the renderer use.

    >>> actions_from_theta(torch.ones(3, 26, 2)).shape
    torch.Size([3, 5, 26])
    """
    theta = torch.as_tensor(theta)
    return torch.einsum("...dp,tp->...td", theta, _step_features(theta.dtype))


def scripted_lift_theta(
    shift: float = 0.25, lift: float = 0.35, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """A hand-made parameter matrix ``theta`` (26, 2): weight shift, then left-leg lift.

    Column 0 (the step-1 posture): both hip rolls ``+shift`` and both ankle rolls
    ``-shift``, which moves the torso over the right foot with both soles flat. Column 1
    (the step-5 posture): the same shift plus a parallel lift of the left leg
    (LHipPitch ``-lift``, LKneePitch ``+2 lift``, LAnklePitch ``-lift``). With
    :func:`nao_features` the movement is shift first, then lift; with the default
    values the robot holds the left sole >= 3 cm up for the whole hold, and without the
    shift (``shift=0``) it does not. Use with :meth:`NaoOneLegEnv.episode`;
    :func:`scripted_lift_actions` gives the per-step offsets.
    """
    theta = torch.zeros(len(JOINT_NAMES), NUM_FEATURES, dtype=dtype)
    for name, v in (("LHipRoll", shift), ("RHipRoll", shift), ("LAnkleRoll", -shift), ("RAnkleRoll", -shift)):
        theta[JOINT_NAMES.index(name), :] = v
    theta[JOINT_NAMES.index("LHipPitch"), 1] = -lift
    theta[JOINT_NAMES.index("LKneePitch"), 1] = 2 * lift
    theta[JOINT_NAMES.index("LAnklePitch"), 1] = -lift
    return theta


def scripted_lift_actions(shift: float = 0.25, lift: float = 0.35) -> torch.Tensor:
    """The per-step action offsets (T=5, 26) of :func:`scripted_lift_theta`."""
    return actions_from_theta(scripted_lift_theta(shift, lift))
