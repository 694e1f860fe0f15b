"""Tasks: observation layout, determinism, obstacles across the path, collisions, rendering."""

import numpy as np
import pytest

from common.robot import Robot
from services.robot_sim.arm import yaw_down
from common.geometry import matrix_to_rot6d
from services.robot_sim.sim import SimRobot, rendering_available
from services.robot_sim.tasks import TASK_NAMES
from services.robot_sim.tasks.base import segment_box_intersects

OBS_DIMS = {"pick_place": 22, "cup_transfer": 22, "peg_insertion": 22, "box_organizing": 34}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_observation_layout(sims, task):
    sim = sims[task]
    assert isinstance(sim, Robot) and sim.is_simulated
    obs = sim.reset(1)
    assert obs.lowdim.dtype == np.float32 and obs.lowdim.shape == (OBS_DIMS[task],)
    assert sim.obs_dim == sum(n for _, n in sim.obs_keys) == OBS_DIMS[task]
    assert [k for k, _ in sim.obs_keys[:3]] == ["ee_pos", "ee_rot6d", "gripper"]
    st = sim.read_state()
    np.testing.assert_allclose(obs.lowdim[:3], st.ee_pos, atol=1e-6)
    np.testing.assert_allclose(obs.lowdim[3:9], st.ee_rot6d, atol=1e-6)
    assert obs.images == {}
    assert not sim.success() and not sim.failed() and not sim.done()
    assert sim.obstacles() == []
    # Without the flag the obstacles do not exist in the physics model at all.
    assert len(sim.task.obstacle_geoms) == 0
    with pytest.raises(KeyError):
        sim.model.geom("obstacle0")


@pytest.mark.parametrize("task", TASK_NAMES)
def test_same_seed_same_initial_state(sims, task):
    sim = sims[task]
    a = sim.reset(42).lowdim
    qa = sim.data.qpos.copy()
    b = sim.reset(43).lowdim
    c = sim.reset(42).lowdim
    np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(qa, sim.data.qpos)
    assert not np.allclose(a, b)


def test_time_limit_and_done(sims):
    sim = sims["pick_place"]
    sim.reset(0)
    hold = sim.read_state().as_action()
    n = int(sim.time_limit * sim.control_hz)
    for _ in range(n - 1):
        sim.command(hold)
        sim.advance()
    assert not sim.done()
    sim.command(hold)
    sim.advance()
    assert sim.done() and not sim.success()
    assert sim.time == pytest.approx(sim.time_limit)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_obstacles_across_path(task):
    sim = SimRobot(task, seed=0, obstacles=True)
    try:
        for seed in range(5):
            sim.reset(seed)
            obst = sim.obstacles()
            assert len(obst) == 1
            o = obst[0]
            assert o["kind"] == "box" and len(o["quat"]) == 4 and len(o["size"]) == 3
            a, b = sim.task.carry_path()
            for z in (0.02, 0.12):  # on the table and at carrying height
                assert segment_box_intersects(
                    [a[0], a[1], z], [b[0], b[1], z], np.array(o["pos"]), o["quat"], o["size"]
                )
            # The obstacle geom exists in physics at the reported pose.
            g = sim.task.obstacle_geoms[0]
            np.testing.assert_allclose(sim.data.geom_xpos[g], o["pos"], atol=1e-9)
            np.testing.assert_allclose(sim.model.geom_size[g], o["size"], atol=1e-9)
    finally:
        sim.close()


def test_two_obstacles_block_approach():
    sim = SimRobot("pick_place", seed=0, obstacles=True, n_obstacles=2)
    try:
        sim.reset(3)
        obst = sim.obstacles()
        assert len(obst) == 2
        ee0 = sim.read_state().ee_pos
        cube = sim.task.body_pose("cube")[0]
        o = obst[1]
        assert segment_box_intersects(ee0, cube, np.array(o["pos"]), o["quat"], o["size"])
    finally:
        sim.close()
    with pytest.raises(ValueError, match="n_obstacles"):
        SimRobot("pick_place", obstacles=True, n_obstacles=3)


def test_arm_obstacle_collisions_counted():
    sim = SimRobot("pick_place", seed=0, obstacles=True)
    try:
        sim.reset(0)
        o = sim.obstacles()[0]
        assert sim.collisions == 0
        R6 = matrix_to_rot6d(yaw_down(0.0))
        # Drive the TCP through the pillar at mid height.
        start = sim.read_state().ee_pos
        target = np.array(o["pos"]) + np.array([0.0, 0.0, 0.0])
        for k in range(1, 301):
            p = start + min(1.0, k / 150) * (target - start)
            sim.command(np.concatenate([p, R6, [1.0]]))
            sim.advance()
        assert sim.collisions >= 1 and sim.collision_ticks >= sim.collisions
    finally:
        sim.close()
    # Without obstacles the same motion counts nothing.
    sim = SimRobot("pick_place", seed=0)
    try:
        for k in range(1, 301):
            p = start + min(1.0, k / 150) * (target - start)
            sim.command(np.concatenate([p, R6, [1.0]]))
            sim.advance()
        assert sim.collisions == 0
    finally:
        sim.close()


@pytest.mark.skipif(not rendering_available(), reason="offscreen rendering (EGL/OSMesa) unavailable")
def test_images():
    sim = SimRobot("pick_place", seed=0, images=True)
    try:
        obs = sim.observe()
        assert set(obs.images) == {"ext0", "ext1", "wrist"}
        for im in obs.images.values():
            assert im.shape == (96, 96, 3) and im.dtype == np.uint8 and im.std() > 5
        big = sim.render("ext1", 160, 120)
        assert big.shape == (120, 160, 3)
        with pytest.raises(ValueError, match="camera"):
            sim.render("nope")
    finally:
        sim.close()


def _settle(sim, ticks=60):
    hold = sim.read_state().as_action()
    for _ in range(ticks):
        sim.command(hold)
        sim.advance()


def test_success_predicates_by_placement(sims):
    sim = sims["pick_place"]
    sim.reset(5)
    pad = sim.task.pad_xy
    sim.task.set_free("cube", [pad[0] + 0.01, pad[1], 0.021])
    _settle(sim)
    assert sim.success() and sim.done()
    sim.task.set_free("cube", [pad[0] + 0.08, pad[1], 0.021])
    _settle(sim)
    assert not sim.success()

    sim = sims["peg_insertion"]
    sim.reset(5)
    h = sim.task.hole_xy
    sim.task.set_free("peg", [h[0], h[1], 0.041])
    _settle(sim)
    assert sim.success()
    sim.task.set_free("peg", [h[0] + 0.1, h[1], 0.041])
    _settle(sim)
    assert not sim.success()


def test_cup_spill_fails_episode(sims):
    sim = sims["cup_transfer"]
    sim.reset(2)
    _settle(sim, 20)
    assert not sim.failed() and sim.task.spilled_count() == 0
    p, _ = sim.task.body_pose("cup")
    # Tip the cup over: the tea falls out and the episode fails for good.
    sim.task.set_free("cup", [p[0], p[1], 0.05], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
    _settle(sim, 80)
    assert sim.failed() and sim.done() and not sim.success()
    sim.reset(2)
    assert not sim.failed()


def test_box_order_matters(sims):
    sim = sims["box_organizing"]
    sim.reset(1)
    s1, s2 = sim.task.slots()
    sim.task.set_free("blue", [s2[0], s2[1], 0.03])
    _settle(sim, 30)
    sim.task.set_free("red", [s1[0], s1[1], 0.03])
    _settle(sim, 30)
    assert sim.task.in_tray("red") and sim.task.in_tray("blue")
    assert sim.failed() and not sim.success()
    sim.reset(1)
    sim.task.set_free("red", [s1[0], s1[1], 0.03])
    _settle(sim, 30)
    sim.task.set_free("blue", [s2[0], s2[1], 0.03])
    _settle(sim, 30)
    assert sim.success() and not sim.failed()


def test_an_object_thrown_out_of_the_scene_ends_the_episode_as_a_failure():
    import mujoco

    sim = SimRobot("pick_place", seed=0, obstacles=True)
    try:
        sim.reset(4)
        assert not sim.failed() and not sim.done()
        sim.task.set_free("cube", [-1047.0, 3.0, 0.02], [1.0, 0.0, 0.0, 0.0])
        mujoco.mj_forward(sim.model, sim.data)
        assert sim.object_lost() and sim.failed() and sim.done() and not sim.success()
    finally:
        sim.close()
