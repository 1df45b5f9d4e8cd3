"""The NAO's physics: one pybullet DIRECT client, its standing state, movement steps, measurements.

pybullet is imported by :func:`~torch_pepper.envs.nao.loader.import_pybullet` when the first
:class:`NaoSim` is built (not when this module is imported), without its banner.

pybullet runs with 1/240 s time steps, 50 solver iterations,
``deterministicOverlappingPairs=1``, lateral friction 1.0 on feet and ground, no
self-collision, ``URDF_USE_INERTIA_FROM_FILE``, and ``POSITION_CONTROL`` with force = URDF
effort, position gain 0.3, velocity gain 1.0 (:class:`NaoSimSettings`). The robot starts in
the facts' ``StandInit_like`` posture with both soles level on the ground (the torso then
leans ~5.7 deg forward), settles for 1 s, and that settled state is saved; every episode
starts by ``restoreState`` of it and re-commands the posture (motor targets are not part of
a pybullet state).
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from . import loader
from .loader import import_pybullet
from .model import IGNORED_ACTION_DIM, JOINT_NAMES, L_HIP_YAW_PITCH, NUM_STEPS
from .reward import HoldRecord, fall_reward, lift_reward, sole_heights
from .settings import NaoSimSettings
from .urdf import FOOT_SIZE, SOLE_OFFSET, foot_box_center, load_facts, standing_posture, temporary_urdf

__all__ = ["NaoSim"]

p = loader.pybullet  # the pybullet module once a NaoSim has been built (every method runs after that)

def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


class _Element:
    """Bookkeeping of one robot of the batch between steps."""

    __slots__ = ("state_id", "targets", "t", "done", "obs")

    def __init__(self) -> None:
        self.state_id: int | None = None
        self.targets: np.ndarray | None = None
        self.t = 1
        self.done = False
        self.obs: dict[str, float] = {}


def _obs(reward, foot, head, fallen, blowup, held) -> dict:
    return {
        "reward": float(reward),
        "left_foot_height": float(foot),
        "head_height": float(head),
        "fallen": bool(fallen),
        "blowup": bool(blowup),
        "held_seconds": float(held),
    }


class NaoSim:
    """One pybullet DIRECT client with the NAO on a ground plane (no torch, no torchrl).

    Owns the physics: the settled standing state, one movement step of one batch element
    (:meth:`advance`), whole episodes (:meth:`run_episode`) and the measurements; its
    pictures are :mod:`~torch_pepper.envs.nao.camera`'s, the reward
    :mod:`torch_pepper.envs.nao.reward`'s.

    Args:
        settings: a :class:`NaoSimSettings` (default: its defaults).
    """

    def __init__(self, settings: NaoSimSettings | None = None) -> None:
        if settings is None:
            settings = NaoSimSettings()
        if not isinstance(settings, NaoSimSettings):
            raise ValueError(f"settings must be a NaoSimSettings, got {type(settings).__name__}")
        self.settings = settings
        global p
        p = import_pybullet()
        facts = load_facts()
        joints = {j["name"]: j for j in facts["joints"]}
        self.lower = np.array([joints[n]["lower"] for n in JOINT_NAMES])
        self.upper = np.array([joints[n]["upper"] for n in JOINT_NAMES])
        self.effort = np.array([joints[n]["effort"] for n in JOINT_NAMES])
        post = standing_posture(facts)
        self.stand = np.array([post[n] for n in JOINT_NAMES], dtype=np.float64)
        c = foot_box_center("l", facts)
        half = np.array(FOOT_SIZE[:2]) / 2
        self._sole_corners = np.array(  # (4, 3) in the left ankle link's frame
            [[c[0] + sx * half[0], c[1] + sy * half[1], -SOLE_OFFSET] for sx in (-1, 1) for sy in (-1, 1)]
        )
        self._sole_centre = np.array([c[0], c[1], -SOLE_OFFSET])
        self._mirror = np.array([1.0, -1.0, 1.0])  # the right sole is the left one mirrored in y
        self.cid = -1
        self._connect()

    # ------------------------------------------------------------------ setup
    def _connect(self) -> None:
        cid = p.connect(p.DIRECT)
        if cid < 0:
            raise RuntimeError("pybullet could not connect in DIRECT mode")
        self.cid = cid
        s, k = self.settings, {"physicsClientId": cid}
        p.resetSimulation(**k)
        p.setGravity(0, 0, -9.81, **k)
        p.setPhysicsEngineParameter(
            fixedTimeStep=s.time_step, numSolverIterations=s.solver_iterations, deterministicOverlappingPairs=1, **k
        )
        plane_col = p.createCollisionShape(p.GEOM_PLANE, **k)
        plane_vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[3, 3, 0.001], rgbaColor=[0.75, 0.78, 0.72, 1], **k
        )
        self.plane = p.createMultiBody(0, plane_col, plane_vis, basePosition=[0, 0, 0], **k)
        p.changeDynamics(self.plane, -1, lateralFriction=s.friction, **k)
        with temporary_urdf() as path:
            self.robot = p.loadURDF(path, [0, 0, 0.5], flags=p.URDF_USE_INERTIA_FROM_FILE, **k)
        names = {
            p.getJointInfo(self.robot, i, **k)[1].decode(): i
            for i in range(p.getNumJoints(self.robot, **k))
        }
        self.joint_ids = [names[n] for n in JOINT_NAMES]
        self.l_foot = names["LAnkleRoll"]  # child link l_ankle
        self.r_foot = names["RAnkleRoll"]
        self.head = names["HeadPitch"]  # child link Head
        self.feet = {self.l_foot, self.r_foot}
        for link in (self.l_foot, self.r_foot):
            p.changeDynamics(self.robot, link, lateralFriction=s.friction, **k)
        n = len(self.joint_ids)  # the motors' fixed arguments, built once (a command per physics step)
        self._motor = dict(forces=self.effort.tolist(), positionGains=[s.position_gain] * n,
                           velocityGains=[s.velocity_gain] * n, physicsClientId=cid)
        inert = p.getDynamicsInfo(self.robot, -1, **k)
        self._base_inertial = (inert[3], inert[4])  # link-frame pose of the base inertial frame
        # the torso link's z axis in the base inertial frame: up = R(base orn) @ this
        self._link_z = np.array(p.getMatrixFromQuaternion(inert[4])).reshape(3, 3)[2]
        self._settle()

    def _k(self) -> dict:
        return {"physicsClientId": self.cid}

    def torso_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and quaternion (4,) of the torso *link* frame (not its inertial frame)."""
        pos, orn = p.getBasePositionAndOrientation(self.robot, **self._k())
        ipos, iorn = p.invertTransform(*self._base_inertial)
        lpos, lorn = p.multiplyTransforms(pos, orn, ipos, iorn)
        return np.array(lpos), np.array(lorn)

    def _set_torso_pose(self, pos, orn) -> None:
        bpos, born = p.multiplyTransforms(pos, orn, *self._base_inertial)
        p.resetBasePositionAndOrientation(self.robot, bpos, born, **self._k())

    def _settle(self) -> None:
        k = self._k()
        for jid, q in zip(self.joint_ids, self.stand):
            p.resetJointState(self.robot, jid, float(q), 0.0, **k)
        # level the left sole: rotate the torso by the inverse of the foot's attitude
        self._set_torso_pose([0, 0, 0.5], [0, 0, 0, 1])
        foot_orn = p.getLinkState(self.robot, self.l_foot, computeForwardKinematics=1, **k)[5]
        tpos, torn = self.torso_pose()
        _, inv_foot = p.invertTransform([0, 0, 0], foot_orn)
        _, new_orn = p.multiplyTransforms([0, 0, 0], inv_foot, [0, 0, 0], torn)
        self._set_torso_pose(tpos, new_orn)
        low = min(self.sole_heights("l")[0], self.sole_heights("r")[0])
        tpos, torn = self.torso_pose()
        tpos[2] -= low - 1e-4
        self._set_torso_pose(tpos, torn)
        self._command(self.stand)
        for _ in range(round(1.0 / self.settings.time_step)):
            p.stepSimulation(**k)
        self.stand_state = p.saveState(**k)
        self.stand_head_height = self.head_height()
        self.stand_up = self._up_vector()

    # ------------------------------------------------------------ measurement
    def sole_heights(self, side: str = "l") -> tuple[float, float, float]:
        """m: lowest point, centre and highest point of the ``side`` ("l"/"r") sole above the ground."""
        link = self.l_foot if side == "l" else self.r_foot
        ls = p.getLinkState(self.robot, link, computeForwardKinematics=1, **self._k())
        z_row = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)[2]
        if side == "l":
            return sole_heights(ls[4][2], z_row, self._sole_corners, self._sole_centre)
        return sole_heights(ls[4][2], z_row, self._sole_corners * self._mirror, self._sole_centre * self._mirror)

    def left_foot_height(self) -> float:
        """m: lowest point of the left sole above the ground."""
        return self.sole_heights("l")[0]

    def head_height(self) -> float:
        """m: height of the head sphere's centre."""
        ls = p.getLinkState(self.robot, self.head, computeForwardKinematics=1, **self._k())
        # the centre is 5.5 cm along the head link's z axis: only the z row's z entry counts
        return float(ls[4][2] + p.getMatrixFromQuaternion(ls[5])[8] * 0.055)

    def _up_vector(self) -> np.ndarray:
        _, orn = self.torso_pose()
        return np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]

    def _check(self) -> tuple[bool, bool]:
        """(fallen, blowup) now: a blow-up (non-finite state, a joint faster than 50 rad/s, the
        base faster than 10 m/s) counts as a fall; so do a tilt beyond ``fall_tilt``, a head
        below ``fall_head_height`` and any link but the feet touching the ground."""
        k = self._k()
        pos, orn = p.getBasePositionAndOrientation(self.robot, **k)
        lin, ang = p.getBaseVelocity(self.robot, **k)
        qd = [s[1] for s in p.getJointStates(self.robot, self.joint_ids, **k)]
        # plain Python on these few numbers: numpy's per-call overhead was most of this test's cost
        vals = (*pos, *orn, *lin, *ang, *qd)
        if (
            not all(map(math.isfinite, vals))
            or max(map(abs, qd)) > 50.0
            or math.hypot(*lin) > 10.0
            or abs(pos[2]) > 3.0
        ):
            return True, True
        up = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3) @ self._link_z
        cosang = max(-1.0, min(1.0, float(up @ self.stand_up)))
        if math.acos(cosang) > self.settings.fall_tilt or self.head_height() < self.settings.fall_head_height:
            return True, False
        for c in p.getContactPoints(self.robot, self.plane, **k):
            if c[3] not in self.feet:
                return True, False
        return False, False

    # ---------------------------------------------------------------- control
    def targets_from_offsets(self, offsets: np.ndarray) -> np.ndarray:
        """Standing posture + offsets (26,), clipped to the limits, RHipYawPitch := LHipYawPitch."""
        q = np.clip(self.stand + np.asarray(offsets, dtype=np.float64), self.lower, self.upper)
        q[IGNORED_ACTION_DIM] = q[L_HIP_YAW_PITCH]
        return q

    def _command(self, q: np.ndarray) -> None:
        p.setJointMotorControlArray(self.robot, self.joint_ids, p.POSITION_CONTROL, targetPositions=q.tolist(),
                                    **self._motor)

    def _move(self, q0: np.ndarray, q1: np.ndarray) -> tuple[int, bool, bool]:
        """Ramp the motor targets from ``q0`` to ``q1`` (minimum jerk) over one movement step.

        Returns (physics steps done, fallen, blowup); it stops at a fall.
        """
        n, every = self.settings.n_move, self.settings.check_every
        self._command(q0)  # saveState does not store motor targets
        for i, a in enumerate(_min_jerk(np.arange(1, n + 1) / n), start=1):
            self._command(q0 + a * (q1 - q0))
            p.stepSimulation(**self._k())
            if i % every == 0 or i == n:
                fallen, blowup = self._check()
                if fallen:
                    return i, True, blowup
        return n, False, False

    def _hold(self, q: np.ndarray, record: HoldRecord) -> tuple[int, bool, bool]:
        """Hold the targets ``q`` for ``hold_seconds``, the left sole's heights into ``record``.

        Returns (physics steps done, fallen, blowup); it stops at a fall.
        """
        n, every = self.settings.n_hold, self.settings.check_every
        self._command(q)
        for j in range(1, n + 1):
            p.stepSimulation(**self._k())
            record.add(*self.sole_heights("l"))
            if j % every == 0 or j == n:
                fallen, blowup = self._check()
                if fallen:
                    return j, True, blowup
        return n, False, False

    # ---------------------------------------------------------------- episode
    def new_element(self) -> _Element:
        """A robot standing in the saved standing state, before step 1."""
        el = _Element()
        el.targets = self.stand.copy()
        el.obs = _obs(0.0, 0.0, self.stand_head_height, False, False, 0.0)
        return el

    def release(self, el: _Element) -> None:
        """Free the pybullet state an element holds between steps."""
        if el.state_id is not None:
            p.removeState(el.state_id, **self._k())
            el.state_id = None

    def advance(self, el: _Element, offsets: np.ndarray, *, keep: bool = True) -> dict:
        """Simulate movement step ``el.t`` of one batch element towards ``posture + offsets`` (26,).

        Returns the step's observation dict (reward, heights, flags, held_seconds); an
        element that is already done gets its last observation back with reward 0. Offsets
        that are not all finite raise a ``ValueError`` (a NaN target would reach the motors).

        ``keep=False``: the element's next step follows at once in this client (one whole
        episode after another, :meth:`run_episode`), so no state is saved for it between
        steps (``saveState`` costs ~4 ms, a tenth of a movement step's physics).
        """
        if el.done:
            return dict(el.obs, reward=0.0)
        offsets = np.asarray(offsets, dtype=np.float64)
        if not np.isfinite(offsets).all():
            raise ValueError(f"NAO movement step {el.t}: the joint offsets are not all finite ({offsets.tolist()}); "
                             "check the policy's parameters (a NaN or infinite theta)")
        s, k = self.settings, self._k()
        if el.state_id is not None:
            p.restoreState(el.state_id, **k)
        elif el.t == 1:
            p.restoreState(self.stand_state, **k)
        q1 = self.targets_from_offsets(offsets)
        last = el.t == NUM_STEPS
        steps, fallen, blowup = self._move(el.targets, q1)
        if last and not fallen:
            hold = HoldRecord(s.height_cap)
            held_steps, fallen, blowup = self._hold(q1, hold)
            steps += held_steps
        foot, head = (0.0, 0.0) if blowup else (self.left_foot_height(), self.head_height())
        held = 0.0
        if fallen:
            reward = fall_reward((el.t - 1) * s.n_move + steps, s)
        elif last:
            reward = lift_reward(hold, head - self.stand_head_height, s)
            held = hold.held_seconds(s.time_step)
        else:
            reward = 0.0
        self.release(el)
        el.targets, el.t, el.done = q1, el.t + 1, fallen or last
        if keep and not el.done:
            el.state_id = p.saveState(**k)
        el.obs = _obs(reward, foot, head, fallen, blowup, held)
        return dict(el.obs)

    def run_episode(self, actions: np.ndarray) -> list[tuple[int, bool, dict]]:
        """One whole episode of the offsets ``actions`` ``(T, 26)``, simulated start to finish.

        Returns ``T + 1`` snapshots ``(step, done, observation)`` of the element: before
        step 1 and after each step (the observation after a step carries its reward). The
        same episode as ``T`` calls of :meth:`advance` interleaved with other elements, to
        ~1e-7 m (pybullet keeps some solver state across ``restoreState``).
        """
        el = self.new_element()
        out = [(el.t, el.done, dict(el.obs))]
        for a in actions:
            obs = self.advance(el, a, keep=False)
            out.append((el.t, el.done, obs))
        return out

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self.cid >= 0:
            with contextlib.suppress(Exception):  # already gone
                p.disconnect(self.cid)
            self.cid = -1

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()
