"""The ideal-arm driver: its contract in isolation, then one stepped episode through the real stack."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from common.execution import Executor, ExecutorConfig
from common.robot import Robot
from services.robot_sim.ideal_arm import IdealArm
from services.robot_sim.server import RobotSimParams, make_robot
from services.robot_sim.sim import SimRobot
from services.robot_sim.tasks import TASK_NAMES
from tests.deploy import tiny_checkpoint


def _hold(arm: IdealArm) -> np.ndarray:
    return arm.read_state().as_action()


def _drive(arm: IdealArm, pos, grip: float, ticks: int) -> None:
    a = _hold(arm)
    a[:3] = pos
    a[9] = grip
    for _ in range(ticks):
        arm.command(a)
        arm.advance()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_observation_layout_and_initial_poses_match_the_simulator(task):
    arm, sim = IdealArm(task, seed=7, obstacles=True), SimRobot(task, seed=7, obstacles=True)
    try:
        assert isinstance(arm, Robot) and arm.is_simulated
        assert arm.obs_keys == sim.obs_keys
        oa, os_ = arm.observe().lowdim, sim.observe().lowdim
        assert oa.shape == os_.shape == (arm.obs_dim,) and oa.dtype == np.float32
        np.testing.assert_allclose(oa[:3], os_[:3], atol=1e-6)  # same start pose
        # same object and target poses (the simulator lets objects settle for 0.1 s: sub-mm)
        np.testing.assert_allclose(oa[10:], os_[10:], atol=1e-3)
        np.testing.assert_allclose([o["pos"] for o in arm.obstacles()], [o["pos"] for o in sim.obstacles()])
        assert arm.time == 0.0 and arm.time_limit == sim.time_limit and not arm.done()
    finally:
        arm.close()
        sim.close()


def test_command_latency_then_first_order_lag():
    arm = IdealArm("pick_place", seed=0, command_latency_s=0.03, tracking_tau_s=0.05)
    p0 = arm.read_state().ee_pos.copy()
    target = p0 + np.array([0.05, 0.0, 0.0])
    a = _hold(arm)
    a[:3] = target
    moved = []
    for _ in range(3 + 5):
        arm.command(a)
        arm.advance()
        moved.append(float(arm.read_state().ee_pos[0] - p0[0]))
    assert moved[:3] == [0.0, 0.0, 0.0]  # 30 ms latency = 3 ticks at 100 Hz
    # after the latency, 5 ticks = 50 ms = one time constant: 1 - 1/e of the step
    assert moved[-1] == pytest.approx(0.05 * (1 - np.exp(-1.0)), rel=1e-6)
    assert arm.read_state().ee_vel[0] > 0
    exact = IdealArm("pick_place", seed=0, command_latency_s=0.0, tracking_tau_s=0.0)
    _drive(exact, target, 1.0, 1)
    np.testing.assert_allclose(exact.read_state().ee_pos, target)


def test_grasp_carry_release_succeeds_and_open_gripper_does_not_grasp():
    arm = IdealArm("pick_place", seed=3)
    cube0 = arm.task.body_pose("cube")[0]
    grasp = cube0 + [0, 0, 0.004]
    _drive(arm, grasp, 1.0, 60)
    _drive(arm, grasp + [0, 0, 0.1], 1.0, 60)  # open gripper: nothing follows
    np.testing.assert_allclose(arm.task.body_pose("cube")[0], cube0)
    _drive(arm, grasp, 1.0, 60)
    _drive(arm, grasp, 0.0, 30)
    assert arm.held == "cube"
    pad = np.array([*arm.task.pad_xy, 0.0])
    _drive(arm, pad + [0, 0, 0.1], 0.0, 80)
    assert arm.task.body_pose("cube")[0][2] > 0.08  # carried up
    assert not arm.success()  # over the pad but still held
    _drive(arm, pad + [0, 0, 0.03], 0.0, 50)
    _drive(arm, pad + [0, 0, 0.03], 1.0, 30)
    assert arm.held is None
    assert arm.task.body_pose("cube")[0][2] == pytest.approx(cube0[2])  # dropped to its rest height
    assert arm.success() and arm.done()


def test_passengers_ride_along_and_tcp_collisions_are_counted():
    arm = IdealArm("cup_transfer", seed=2, obstacles=True)
    cup = arm.task.body_pose("cup")[0]
    grasp = cup + [0, 0, arm._grasp_dz["cup"]]
    _drive(arm, grasp, 1.0, 60)
    _drive(arm, grasp, 0.0, 30)
    _drive(arm, grasp + [0, 0, 0.1], 0.0, 60)
    assert arm.held == "cup" and arm.task.spilled_count() == 0 and not arm.failed()
    pillar = np.asarray(arm.obstacles()[0]["pos"])
    _drive(arm, np.array([pillar[0], pillar[1], 0.5]), 0.0, 80)  # well above the pillar
    n0 = arm.collisions
    assert not arm._in_contact
    _drive(arm, np.array([pillar[0], pillar[1], 0.1]), 0.0, 80)  # down into it
    assert arm.collisions == n0 + 1 and arm.collision_ticks > 0


def test_bad_input_is_refused():
    arm = IdealArm("pick_place")
    a = _hold(arm)
    a[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        arm.command(a)
    with pytest.raises(ValueError, match="shape"):
        arm.command(np.zeros(9))
    with pytest.raises(ValueError, match="command_latency_s"):
        IdealArm("pick_place", command_latency_s=-0.1)
    with pytest.raises(ValueError, match="grasp_close"):
        IdealArm("pick_place", grasp_close=0.7, grasp_release=0.6)
    with pytest.raises(ValueError, match="task_name"):
        IdealArm("no_such_task")


def test_one_switch_selects_it_and_the_executor_drives_it():
    robot = make_robot(RobotSimParams(driver="ideal", task="pick_place", driver_params={"time_limit_s": 1.0}))
    assert isinstance(robot, IdealArm) and robot.time_limit == 1.0
    ex = Executor(robot, ExecutorConfig(mode="stepped"))
    ex.start_episode(0)
    res = ex.tick()  # step 0: observe and ask for the first chunk
    assert res.request is not None and res.request.observations.shape[-1] == robot.obs_dim
    p0 = robot.read_state().ee_pos.copy()
    plan = np.repeat(robot.read_state().as_action()[None], 16, axis=0)
    plan[:, 0] += np.linspace(0.0, 0.03, 16)
    ex.submit_chunk(res.request.request_id, res.request.obs_step, actions=plan, trajectory=None, goal=plan[-1, :3])
    stop = threading.Event()
    guard = threading.Timer(20.0, stop.set)  # never hang the suite if the executor waited
    guard.start()
    try:
        ran = ex.run(n_ticks=60, stop=stop)  # 6 steps: before the next request is due
    finally:
        guard.cancel()
    st = robot.read_state()
    assert ran == 60 and np.isfinite(st.ee_pos).all()
    assert st.ee_pos[0] > p0[0] + 0.004  # it followed the chunk, through the latency and lag


def test_stepped_episode_through_the_unchanged_services(tmp_path, tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    from lago.eval.run import EvalSpec, run_eval

    ckpt = tiny_checkpoint(tmp_path_factory.getbasetemp())
    spec = EvalSpec(
        task="pick_place",
        checkpoint=str(ckpt),
        clock="stepped",
        delay=1,
        episodes=1,
        seed=1000,
        name="ideal",
        device="cpu",
        extra_params={
            "robot_sim": {
                "driver": "ideal",
                "driver_params": {"time_limit_s": 5.0},
                "chunk_timeout_s": 30.0,
                "wait_timeout_s": 60.0,
            }
        },
    )
    agg, per_ep, run_dir = run_eval(spec, tmp_path, live=False)
    assert agg["episodes"] == 1
    summary = json.loads((run_dir / "episodes" / "episode_0000.json").read_text())
    assert summary["outcome"] in ("success", "failure", "timeout")  # finished, not aborted
    assert summary["time_s"] <= 5.0 + 1e-6 and summary["chunks"] >= 3
    log = (run_dir / "stack.log").read_text()
    assert "Traceback" not in log, log[-3000:]


def test_images_show_the_arm_posed_at_the_ideal_tcp():
    from services.robot_sim.sim import rendering_available

    if not rendering_available():
        pytest.skip("no offscreen GL here")
    arm = IdealArm("pick_place", seed=1, images=True, cameras=("ext0", "wrist"), image_size=32)
    try:
        _drive(arm, arm.read_state().ee_pos + [0.1, 0.05, -0.1], 1.0, 40)
        obs = arm.observe()
        assert set(obs.images) == {"ext0", "wrist"}
        assert obs.images["ext0"].shape == (32, 32, 3) and obs.images["ext0"].dtype == np.uint8
        # the rendered arm's TCP (posed by IK, for pictures only) is where the ideal arm is
        np.testing.assert_allclose(arm.data.site_xpos[arm.arm.site], arm.read_state().ee_pos, atol=2e-3)
    finally:
        arm.close()
