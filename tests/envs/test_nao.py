"""NAO one-leg env (``envs/nao``): URDF, standing, scripted lift, specs, determinism,
settings, worker pool, render, the banner-free pybullet import."""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from torch_pepper.rollouts.nao import NaoRolloutPool
from torch_pepper.envs.nao import (
    IGNORED_ACTION_DIM,
    JOINT_NAMES,
    NUM_STEPS,
    NaoOneLegEnv,
    NaoSimSettings,
    actions_from_theta,
    import_pybullet,
    nao_features,
    scripted_lift_actions,
    scripted_lift_theta,
)
from torch_pepper.envs.nao.reward import sole_heights
from torch_pepper.envs.nao.urdf import load_facts, nao_urdf, temporary_urdf
from torch_pepper.plotting.nao import save_pose_grid

torch.set_num_threads(1)
p = import_pybullet()


@pytest.fixture(scope="module")
def env1():
    env = NaoOneLegEnv([1])
    yield env
    env.close()


def _ret(td):
    return td["next", "reward"].sum((-2, -1))


def test_urdf_matches_facts_and_loads():
    facts = load_facts()
    text = nao_urdf()
    assert text.count('type="revolute"') == 26
    cid = p.connect(p.DIRECT)
    try:
        with temporary_urdf() as path:
            assert os.path.exists(path)
            robot = p.loadURDF(path, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        assert not os.path.exists(path)  # temp file cleaned up
        assert p.getNumJoints(robot, physicsClientId=cid) == 26
        by_name = {j["name"]: j for j in facts["joints"]}
        total = p.getDynamicsInfo(robot, -1, physicsClientId=cid)[0]
        for i in range(26):
            info = p.getJointInfo(robot, i, physicsClientId=cid)
            j = by_name[info[1].decode()]
            assert info[2] == p.JOINT_REVOLUTE
            assert info[8] == pytest.approx(j["lower"]) and info[9] == pytest.approx(j["upper"])
            assert info[10] == pytest.approx(j["effort"]) and info[11] == pytest.approx(j["velocity"])
            total += p.getDynamicsInfo(robot, i, physicsClientId=cid)[0]
        # facts' 5.305 kg plus the two 5 g gripper floors
        assert total == pytest.approx(facts["total_mass_kept_links_kg"] + 2 * (0.005 - 1.8e-5), abs=1e-4)
    finally:
        p.disconnect(cid)


def test_stands_in_standing_posture_for_two_seconds(env1):
    sim = env1.sim
    k = {"physicsClientId": sim.cid}
    p.restoreState(sim.stand_state, **k)
    sim._command(sim.stand)
    assert abs(sim.left_foot_height()) < 2e-3 and abs(sim.sole_heights("r")[0]) < 2e-3
    heights = []
    for i in range(round(2.0 / sim.settings.time_step)):
        p.stepSimulation(**k)
        heights.append(sim.torso_pose()[0][2])
        if i % 24 == 0:
            assert sim._check() == (False, False)
    heights = np.array(heights)
    assert heights.max() - heights.min() < 0.01
    assert 0.30 < heights.mean() < 0.34  # measured: 0.320 m
    assert sim.head_height() > 0.45


def test_zero_offsets_stand_still(env1):
    td = env1.episode(torch.zeros(1, 26, 2))
    assert not td["next", "fallen"].any()
    assert abs(td["next", "left_foot_height"][0, -1].item()) < 3e-3
    assert td["next", "held_seconds"][0, -1].item() == 0.0
    r = td["next", "reward"][0, :, 0]
    assert torch.all(r[:-1] == 0) and 0.5 < r[-1].item() < 2.0  # exp(~0)


def test_scripted_weight_shift_and_lift_balances():
    """The documented scripted lift (shift over the right foot, then lift) holds >= 3 cm;
    the same lift without the weight shift does not work (the task is not trivial)."""
    env = NaoOneLegEnv([2])
    td = env.episode(torch.stack([scripted_lift_theta(), scripted_lift_theta(shift=0.0)]))
    foot = td["next", "left_foot_height"][:, -1, 0]
    held = td["next", "held_seconds"][:, -1, 0]
    fallen = td["next", "fallen"][:, -1, 0]
    assert not fallen[0] and foot[0] >= 0.03 and held[0] >= 1.9
    assert fallen[1] or held[1] < 1.0
    assert _ret(td)[0] > 10 * _ret(td)[1]
    acts = scripted_lift_actions()
    assert acts.shape == (NUM_STEPS, 26)
    assert torch.equal(td["action"][0], acts)  # one theta -> actions routine
    torch.testing.assert_close(acts, nao_features()(torch.arange(1, NUM_STEPS + 1)) @ scripted_lift_theta().T)
    env.close()


def test_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    env = NaoOneLegEnv([2], seed=0)
    check_env_specs(env, seed=0)
    env.close()


def test_episode_keys_padding_and_determinism():
    torch.manual_seed(0)
    theta = torch.randn(3, 26, 2) * 0.1
    theta[2] = 0.0
    theta[2, JOINT_NAMES.index("LHipRoll")] = 0.6  # a kick sideways that topples it
    theta[2, JOINT_NAMES.index("RHipRoll")] = -0.6
    theta[2, JOINT_NAMES.index("LHipPitch")] = -1.0
    env = NaoOneLegEnv([3])
    a = env.episode(theta)
    assert a.batch_size == torch.Size([3, NUM_STEPS]) and a.names[-1] == "time"
    for key in ("step", "features", "action", ("next", "reward"), ("next", "done"), ("next", "terminated"),
                ("next", "left_foot_height"), ("next", "head_height"), ("next", "fallen"),
                ("next", "held_seconds"), ("next", "blowup")):
        assert key in a.keys(True), key
    assert a["exploration", "theta"].shape == (3, NUM_STEPS, 26, 2)
    assert torch.equal(a["step"][0, :, 0], torch.arange(1, NUM_STEPS + 1))
    torch.testing.assert_close(a["features"][0], nao_features()(torch.arange(1, 6)))
    assert (a["next", "reward"] >= 0).all()
    # the faller: done from the fall on, padded with reward 0
    fell = a["next", "fallen"][2, :, 0]
    assert fell.any()
    first = int(fell.nonzero()[0])
    assert first < NUM_STEPS - 1
    assert a["next", "done"][2, first:, 0].all() and not a["next", "done"][2, :first, 0].any()
    assert (a["next", "reward"][2, first + 1:] == 0).all()
    assert a["next", "reward"][2, first].item() < 1e-3  # the fall penalty
    # episode() simulates each robot start to finish; torchrl's step loop interleaves the
    # robots step by step (saveState/restoreState between them): the same episodes, to ~1e-7
    td, steps = env.reset(), []
    for t in range(NUM_STEPS):
        td = env.step(td.exclude("next").set("action", a["action"][:, t]))
        steps.append(td.clone())
        td = td.get("next").exclude("reward")
    looped = torch.stack(steps, dim=-1)
    assert set(looped.keys(True, True)) == set(a.exclude("exploration").keys(True, True))
    for key in looped.keys(True, True):
        torch.testing.assert_close(looped[key], a[key], atol=1e-6, rtol=1e-4, msg=str(key))
    # same actions -> same return, bit for bit, also in a fresh env and in another batch layout
    b = env.episode(theta)
    assert torch.equal(_ret(a), _ret(b))
    env2 = NaoOneLegEnv([1])
    c = env2.episode(theta[1:2])
    assert torch.equal(_ret(c)[0], _ret(a)[1])
    assert torch.equal(c["next", "left_foot_height"][0], a["next", "left_foot_height"][1])
    env.close()
    env2.close()


def test_rhipyawpitch_follows_lhipyawpitch(env1):
    sim = env1.sim
    off = np.zeros(26)
    off[IGNORED_ACTION_DIM] = 0.5
    q = sim.targets_from_offsets(off)
    assert q[IGNORED_ACTION_DIM] == q[JOINT_NAMES.index("LHipYawPitch")] == sim.stand[2]
    off[:] = 10.0
    q = sim.targets_from_offsets(off)
    assert np.all(q <= sim.upper) and np.all(q >= sim.lower)


def test_blowup_ends_episode_as_fall(env1):
    sim = env1.sim
    k = {"physicsClientId": sim.cid}
    good = sim.stand_state
    p.restoreState(good, **k)
    p.resetBaseVelocity(sim.robot, [0, 0, 60.0], [0, 0, 0], **k)
    sim.stand_state = p.saveState(**k)
    try:
        td = env1.episode(torch.zeros(1, 26, 2))
    finally:
        p.removeState(sim.stand_state, **k)
        sim.stand_state = good
    assert td["next", "blowup"][0, 0, 0] and td["next", "fallen"][0, 0, 0] and td["next", "done"][0].all()
    assert torch.isfinite(td["next", "reward"]).all() and (td["next", "reward"] >= 0).all()
    assert env1.episode(torch.zeros(1, 26, 2))["next", "reward"][0, -1].item() > 0.5  # recovered


def test_worker_pool_bit_identical_settings_travel_and_dead_worker_named(env1, capfd):
    """The pool equals the in-process env bit for bit with the same (non-default) settings,
    which reach the workers; a smaller call reuses the workers; a dead worker is named; the
    workers (which share this process's stdout and stderr) print no pybullet banner."""
    settings = NaoSimSettings(reward_scale=0.02, step_seconds=0.3)
    torch.manual_seed(1)
    theta = torch.randn(3, 26, 2) * 0.1  # 3 robots over 2 workers: one takes two
    single = NaoOneLegEnv([3], settings=settings).episode(theta)
    with NaoRolloutPool(workers=2, settings=settings) as pool:
        par = pool.episode(theta)
        assert par.batch_size == single.batch_size
        for key in single.keys(True, True):
            assert torch.equal(single[key], par[key]), key
        pids = pool.worker_pids
        assert len(pids) == 2 and all(pid != os.getpid() for pid in pids)
        # a smaller call (the mean policies' evaluation) reuses the workers. An episode run
        # start to finish does not depend on what its client ran before (whichever worker
        # takes it from the queue): the same batch in reverse order gives the same episodes.
        # Only the actions of a batch of another size may differ, by float32 rounding of the
        # batched features @ theta^T (~1e-8 rad), so a call of one equals one alone
        small = pool.episode(theta[1:2])
        assert pool.worker_pids == pids
        alone = NaoOneLegEnv([1], settings=settings).episode(theta[1:2])
        reversed_order = NaoOneLegEnv([3], settings=settings).episode(theta.flip(0))
        for key in single.keys(True, True):
            assert torch.equal(alone[key], small[key]), key
            assert torch.equal(reversed_order[key].flip(0), single[key]), key
        # the settings did reach the workers: the default simulator gives another episode
        default = env1.episode(theta[1:2])
        assert not torch.equal(default["next", "reward"], small["next", "reward"])
        os.kill(pids[1], signal.SIGKILL)
        pool.worker_processes[1].join(5)
        with pytest.raises(RuntimeError, match=rf"NaoRolloutPool worker 1 \(pid {pids[1]}, exit code -9\) died while "
                                               r"idle between calls \(found dead before a call of 3 episodes\)"):
            pool.episode(theta)
        assert pool.worker_pids == []  # stopped; the next call starts fresh workers
    captured = capfd.readouterr()
    assert "pybullet build time" not in captured.out + captured.err


def test_settings_are_frozen_validated_and_picklable():
    s = NaoSimSettings(hold_seconds=3, solver_iterations=50.0)
    assert isinstance(s.hold_seconds, float) and isinstance(s.solver_iterations, int)
    assert (s.n_move, s.n_hold, s.episode_steps) == (96, 720, 5 * 96 + 720)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.reward_scale = 1.0
    assert pickle.loads(pickle.dumps(s)) == s and s != NaoSimSettings()
    assert len(dataclasses.fields(NaoSimSettings)) == 16
    for bad, match in (({"hold_seconds": 1.0}, "hold_seconds"), ({"reward_scale": 0.0}, "reward_scale"),
                       ({"time_step": float("nan")}, "time_step"), ({"check_every": "x"}, "check_every")):
        with pytest.raises(ValueError, match=match):
            NaoSimSettings(**bad)
    with pytest.raises(ValueError, match="NaoSimSettings"):
        NaoOneLegEnv([1], settings={"hold_seconds": 2.0})


def test_actions_from_theta_is_theta_times_features():
    theta = torch.randn(2, 3, 26, 2, dtype=torch.float64)
    phi = nao_features()(torch.arange(1, NUM_STEPS + 1)).double()  # (T, p)
    expected = torch.stack([theta @ phi[t] for t in range(NUM_STEPS)], dim=-2)  # a_t = theta phi_t
    torch.testing.assert_close(actions_from_theta(theta), expected, rtol=1e-12, atol=1e-12)


_BANNER_SCRIPT = textwrap.dedent("""
    import sys
    import torch_pepper.envs, torch_pepper.envs.nao, torch_pepper.tasks.nao
    assert "pybullet" not in sys.modules, "imported at import time"
    from torch_pepper.envs.nao import NaoSim
    NaoSim().close()
    assert "pybullet" in sys.modules
    print("built")
""")


def test_pybullet_imported_late_and_without_banner(tmp_path):
    """Importing the NAO modules does not import pybullet; building a simulator does, and
    prints no build-time banner (stdout and stderr are pipes here, so C's buffered output
    would show at exit). The pool's workers are checked in the pool test."""
    script = tmp_path / "banner.py"
    script.write_text(_BANNER_SCRIPT)
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout == "built\n"
    assert "pybullet build time" not in res.stderr


def test_render_pose_and_grid(env1, tmp_path):
    img = env1.render_pose(torch.zeros(26), simulate=False, width=160, height=120)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
    blue = (img[..., 2] > 150) & (img[..., 0] < 120)  # the left foot is blue
    assert blue.sum() > 5
    lifted = env1.render_pose(theta=scripted_lift_theta(), width=160, height=120)
    assert lifted.shape == img.shape and not np.array_equal(lifted, img)
    path = save_pose_grid(tmp_path / "grid.png", [img, lifted], ["stand", "lift"])
    assert os.path.getsize(path) > 1000


def test_non_finite_actions_are_refused(env1):
    theta = torch.zeros(1, 26, 2)
    theta[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="movement step 1: the joint offsets are not all finite"):
        env1.episode(theta)
    assert env1.episode(torch.zeros(1, 26, 2))["next", "reward"][0, -1].item() > 0.5  # the env still works


def test_sole_heights_routine(env1):
    """The one sole-height routine: exact on a flat and a tilted sole; the sim's standing soles are flat."""
    corners = np.array([[sx * 0.08, sy * 0.045, -0.045] for sx in (-1, 1) for sy in (-1, 1)])
    centre = np.array([0.0, 0.0, -0.045])
    assert sole_heights(0.145, np.array([0.0, 0.0, 1.0]), corners, centre) == pytest.approx((0.1, 0.1, 0.1))
    a = 0.3  # rotated about the link's y axis: z row = (-sin a, 0, cos a)
    low, mid, top = sole_heights(0.2, np.array([-np.sin(a), 0.0, np.cos(a)]), corners, centre)
    assert low == pytest.approx(0.2 - 0.08 * np.sin(a) - 0.045 * np.cos(a))
    assert top == pytest.approx(0.2 + 0.08 * np.sin(a) - 0.045 * np.cos(a))
    assert mid == pytest.approx(0.2 - 0.045 * np.cos(a))
    sim = env1.sim
    p.restoreState(sim.stand_state, physicsClientId=sim.cid)
    for side in ("l", "r"):
        low, mid, top = sim.sole_heights(side)
        assert low <= mid <= top < low + 0.01 and abs(low) < 2e-3  # standing: flat on the ground
    assert sim.left_foot_height() == sim.sole_heights("l")[0]
