"""NAO learns to stand on its right leg (thesis Sec. 4.2): a batched torchrl env over pybullet.

One module per role: :mod:`.urdf` (the robot from the package's ``nao_facts.json``),
:mod:`.model` (joints, features, theta -> actions, the scripted lift), :mod:`.settings`
(:class:`NaoSimSettings`), :mod:`.sim` (pybullet physics and measurements, :class:`NaoSim`),
:mod:`.reward` (the reward, the sole heights, the success rule), :mod:`.camera` (its pictures), :mod:`.env`
(:class:`NaoOneLegEnv`); its worker pools are in :mod:`torch_pepper.rollouts.nao`. Importing this package
does not import pybullet; building a :class:`NaoSim` does (without its banner).

Action (26 joint-angle offsets, rad, from the standing posture)
---------------------------------------------------------------
In the order :data:`JOINT_NAMES` (the facts' NAOqi order): HeadYaw, HeadPitch,
LHipYawPitch, LHipRoll, LHipPitch, LKneePitch, LAnklePitch, LAnkleRoll, RHipYawPitch,
RHipRoll, RHipPitch, RKneePitch, RAnklePitch, RAnkleRoll, LShoulderPitch, LShoulderRoll,
LElbowYaw, LElbowRoll, LWristYaw, LHand, RShoulderPitch, RShoulderRoll, RElbowYaw,
RElbowRoll, RWristYaw, RHand. Target = standing posture + offset, clipped to the joint
limits (LHand/RHand are 0..1 open ratios, offsets in those units).
**RHipYawPitch coupling**: on the real NAO both hip-yaw-pitch joints are one motor. The
RHipYawPitch motor is commanded to the (clipped) LHipYawPitch target; the RHipYawPitch entry
of the action (index 8, :data:`IGNORED_ACTION_DIM`) has no effect. So the learner really has
25 effective joints; a policy may explore dimension 8 freely, it changes nothing.

Episode
-------
``T = 5`` movement steps. Step ``t`` moves the motor targets from the previous step's
targets (the standing posture before step 1) to ``posture + a_t`` along a minimum-jerk
ramp of ``step_seconds`` (0.4 s), then step ``T`` holds the last targets for
``hold_seconds`` (2 s) so that balance is tested. A fall (any link other than the two feet
touching the ground, the head centre below ``fall_head_height`` = 0.3 m (0.50 m standing),
or the torso tilted more than ``fall_tilt`` = 1.2 rad from its standing attitude; bending
forward at the hips alone is not a fall) ends the episode; so does a physics blow-up
(non-finite state, joint speed over 50 rad/s or base speed over 10 m/s), counted as a fall
with ``blowup=True``. All settings: :class:`NaoSimSettings`.

Observations: ``"step"`` (int64, ``(*B, 1)``, the 1-based index of the step the next action
is for, ``T + 1`` after the last), ``"features"`` (``(*B, 2)``, the Gaussian time features
of that step), and the measurements ``"left_foot_height"`` (m, lowest point of the left
sole above the ground, at the end of the step, i.e. at the end of the hold after step T),
``"head_height"`` (m, centre of the head sphere), ``"fallen"`` and ``"blowup"`` (bool),
``"held_seconds"`` (s: after step T, the longest run of the hold during which the left
sole's lowest point stayed >= 3 cm above the ground; 0 at other steps and after a fall).

Features: :func:`nao_features` = ``GaussianTimeFeatures(2, variance=2, spacing=4, first=1)``
-- centres on the first and the last step, so the two parameters of a joint are
essentially its offset at step 1 (phi = 0.98, 0.02) and at step 5 (0.02, 0.98), with a
smooth sigmoid in between (0.88, 0.5, 0.12 at steps 2-4).

Reward (>= 0, an "improper probability" for EM)
-----------------------------------------------
Only the episode's last step is rewarded (steps before it get 0, so ``Q_t`` is the return
at every step): ``r = exp(score / reward_scale)`` with ``reward_scale`` = 0.01 m and

- no fall: ``score = mean_hold(h_low) + centre_weight * mean_hold(h_centre)
  + head_weight * min(0, h_head_end - h_head_stand)``, where ``h_low``/``h_centre`` are the
  lowest point and the centre of the left sole above the ground, each capped at
  ``height_cap`` = 6 cm (twice the 3 cm of a success) and averaged over the hold
  (so a foot that is lifted *and kept up* scores, and a foot that tilts off the ground
  earns a little before it is fully up; ``centre_weight`` = 0.25; an optional
  ``top_weight`` (default 0) adds the sole's highest point the same way), and the head term
  (weight 0.5) only punishes a head lower than when standing (crouching, sagging): a
  reward for raising the head would pull the search towards stretched knees, which
  does nothing for the lift;
- fall (or blow-up) at physics time ``tau`` of an episode of length ``L``:
  ``score = fall_score + 0.02 * tau / L`` (``fall_score`` = -0.1 m), i.e. a reward of
  ~e^-10 .. e^-8 against ~1 for standing still: a clear penalty, still ordered (a later
  fall is better) so that EM has something to follow if every rollout falls.

Each centimetre of sustained foot height multiplies the weight by e; with 5 elites of 20
that focuses the update on the best lifts without discarding the others. The cap is what
makes the learned stance safe: without it (measured, 10 trials of ``torch-pepper nao``,
``height_cap=inf``) the reward keeps growing with the foot height, the search keeps
pushing the foot up towards the edge of balance, and the mean policy of 3 of 10 trials
fell at iteration 16 (4/10 successes). With the cap a higher foot earns nothing, so the
elites differ in the head term (upright, not crouched) and in not falling.

Success (:func:`succeeded`, the task's one rule): the left sole at least 3 cm up at the end
of the hold, held at least 1 s, no fall.

Actions that are not all finite are refused with a ``ValueError`` (never sent to the motors).

Batches: ``batch_size = [*B]`` (e.g. ``[H]`` or ``[trials, H]``) of independent robots,
simulated one after another in the env's own pybullet client (each element's state is a
saved pybullet state). :meth:`NaoOneLegEnv.episode` runs whole episodes from a parameter
tensor; :class:`~torch_pepper.rollouts.nao.NaoRolloutPool` spreads them over worker processes and gives bit-identical
results.
"""

from __future__ import annotations

from .env import NaoOneLegEnv
from .model import (
    IGNORED_ACTION_DIM,
    JOINT_NAMES,
    NUM_FEATURES,
    NUM_STEPS,
    actions_from_theta,
    nao_features,
    scripted_lift_actions,
    scripted_lift_theta,
)
from .reward import LIFT_HEIGHT, SUCCESS_SECONDS, succeeded
from .settings import NaoSimSettings
from .loader import import_pybullet
from .sim import NaoSim

__all__ = [
    "IGNORED_ACTION_DIM",
    "JOINT_NAMES",
    "LIFT_HEIGHT",
    "NUM_FEATURES",
    "NUM_STEPS",
    "SUCCESS_SECONDS",
    "NaoOneLegEnv",
    "NaoSim",
    "NaoSimSettings",
    "actions_from_theta",
    "import_pybullet",
    "nao_features",
    "scripted_lift_actions",
    "scripted_lift_theta",
    "succeeded",
]
