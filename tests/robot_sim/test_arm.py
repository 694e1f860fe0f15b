"""Arm model and IK controller: reaching accuracy, joint limits, state readouts."""

import numpy as np
import pytest

from common.geometry import matrix_to_rot6d, rotation_error
from services.robot_sim.arm import FINGER_MAX, HOME_Q, Q_MAX, Q_MIN, yaw_down
from services.robot_sim.sim import SimRobot


@pytest.fixture(scope="module")
def sim():
    s = SimRobot("pick_place", seed=0)
    yield s
    s.close()


def _hold(sim, action, ticks):
    qs = []
    for _ in range(ticks):
        sim.command(action)
        sim.advance()
        qs.append(sim.arm.q)
    return np.array(qs)


def test_model_timing_and_home_pose(sim):
    assert sim.model.opt.timestep == pytest.approx(0.002)
    assert sim.physics_per_control == 5 and sim.control_hz == 100
    p, R = sim.arm.fk(HOME_Q)
    # Home pose of the Panda: TCP in front of the base, pointing down.
    assert 0.25 < p[0] < 0.35 and abs(p[1]) < 1e-6 and 0.4 < p[2] < 0.55
    assert np.linalg.norm(rotation_error(yaw_down(0.0), R)) < 1e-3


def test_ik_reaches_random_targets_within_2mm(sim):
    rng = np.random.default_rng(1)
    worst = 0.0
    for i in range(6):
        sim.reset(100 + i)
        # Objects out of the way so the reach is free space.
        sim.task.set_free("cube", [0.0, -0.6, 0.02])
        target = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25), rng.uniform(0.06, 0.4)])
        R = yaw_down(rng.uniform(-0.8, 0.8))
        a = np.concatenate([target, matrix_to_rot6d(R), [1.0]])
        qs = _hold(sim, a, 250)
        err = np.linalg.norm(sim.arm.ee_pos() - target)
        worst = max(worst, err)
        assert err < 0.002, f"target {target}: error {err * 1000:.2f} mm"
        assert np.linalg.norm(rotation_error(R, sim.arm.ee_rot())) < 0.01
        assert np.all(qs >= Q_MIN - 1e-3) and np.all(qs <= Q_MAX + 1e-3)
        assert np.linalg.norm(sim.read_state().ee_vel) < 0.01  # settled


def test_unreachable_target_respects_joint_limits(sim):
    sim.reset(3)
    far = np.concatenate([[1.4, 0.9, 1.2], matrix_to_rot6d(yaw_down(2.5)), [0.0]])
    qs = _hold(sim, far, 300)
    assert np.all(np.isfinite(qs))
    assert np.all(qs >= Q_MIN - 1e-3) and np.all(qs <= Q_MAX + 1e-3)
    # The reference itself is clamped inside the margin.
    assert np.all(sim.arm.q_ref >= Q_MIN) and np.all(sim.arm.q_ref <= Q_MAX)
    # It still gets as close as it can (moves toward the target).
    assert np.linalg.norm(sim.arm.ee_pos() - far[:3]) < np.linalg.norm(np.array([0.31, 0, 0.47]) - far[:3])


def test_gripper_opening_and_velocity(sim):
    sim.reset(4)
    st = sim.read_state()
    assert st.gripper == pytest.approx(1.0, abs=1e-3)
    _hold(sim, np.concatenate([st.ee_pos, st.ee_rot6d, [0.0]]), 60)
    assert sim.read_state().gripper < 0.05
    assert sim.data.qpos[sim.arm.fqadr].max() <= FINGER_MAX + 1e-4
    # Moving at a known speed: measured linear velocity matches the finite difference.
    start = sim.read_state().ee_pos
    vel = []
    for k in range(1, 41):
        p = start + np.array([0.0, 0.0025 * k, 0.0])
        sim.command(np.concatenate([p, st.ee_rot6d, [0.0]]))
        sim.advance()
        vel.append(sim.read_state().ee_vel)
    assert np.mean(np.array(vel)[20:, 1]) == pytest.approx(0.25, rel=0.1)


def test_command_validation(sim):
    with pytest.raises(ValueError, match="shape"):
        sim.command(np.zeros(9))
    bad = sim.read_state().as_action()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        sim.command(bad)
    with pytest.raises(ValueError, match="task_name"):
        SimRobot("no_such_task")


def test_hand_speed_is_capped_whatever_the_command(sim):
    """Targets that jump across the workspace with flipped orientations every few ticks (what a
    forged chunk stream can ask) move the hand at most at the servos' TCP speed limit."""
    cfg = sim.arm.cfg
    rng = np.random.default_rng(5)
    sim.reset(4)
    v_max, w_max = 0.0, 0.0
    p_prev, R_prev = sim.arm.ee_pos(), sim.arm.ee_rot()
    a = None
    for k in range(400):
        if k % 7 == 0:
            R = yaw_down(rng.uniform(-3.0, 3.0)) @ np.diag([1.0, -1.0, -1.0]) ** int(rng.integers(2))
            a = np.concatenate(
                [rng.uniform([0.25, -0.45, 0.02], [0.8, 0.45, 0.6]), matrix_to_rot6d(R), [float(rng.integers(2))]]
            )
        sim.command(a)
        sim.advance()
        p, Rm = sim.arm.ee_pos(), sim.arm.ee_rot()
        v_max = max(v_max, float(np.linalg.norm(p - p_prev)) / 0.01)
        w_max = max(w_max, float(np.linalg.norm(rotation_error(Rm, R_prev))) / 0.01)
        p_prev, R_prev = p, Rm
    # the servo follows its capped reference, catching up on its lag by up to a quarter more
    # (measured: 1.84 m/s and 4.4 rad/s here; 3.1 m/s and 10 rad/s without the cap)
    assert v_max < 1.35 * cfg.max_tcp_speed, v_max
    assert w_max < 1.6 * cfg.max_tcp_rot_speed, w_max
    assert v_max > 0.5 * cfg.max_tcp_speed  # and it did try to go fast
