"""The simulator's arm parts (the ``scene`` message's ``arm``) and its contact onsets per body."""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import pytest
from pydantic import ValidationError

from common.codec import decode, encode
from common.config import StackConfig
from common.execution import ExecutorConfig
from common.geometry import rot6d_to_matrix
from common.messages import ArmPart, Scene
from services.robot_sim.episodes import EpisodeRunner
from services.robot_sim.server import RobotSimParams
from services.robot_sim.sim import SimRobot
from services.robot_sim.tasks.base import ARM_PART_BODIES


def _dist_to_segment(x, a, b):
    d = b - a
    t = np.clip((x - a) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[:, None] * d), axis=1)


def _geom_points(model, data, g, n=7):
    """Points on the surface of a capsule or box geom (world coordinates)."""
    x, R, s = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3), model.geom_size[g]
    u = np.linspace(-1, 1, n)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        grid = np.array(np.meshgrid(u, u, u, indexing="ij")).reshape(3, -1).T
        on_face = np.abs(grid).max(axis=1) == 1.0
        return x + (grid[on_face] * s) @ R.T
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1) * s[0]
    pts = [ring + [0, 0, z * s[1]] for z in u]
    return x + np.concatenate(pts) @ R.T


@pytest.fixture(scope="module")
def sim():
    return SimRobot("pick_place", obstacles=True, seed=3)


def test_parts_contain_the_arm_from_the_forearm_on(sim):
    rng = np.random.default_rng(0)
    for q in (None, *(sim.arm.q + rng.uniform(-0.4, 0.4, size=(3, 7)))):
        if q is not None:
            sim.arm.set_joints(q, gripper=1.0)
            mujoco.mj_forward(sim.model, sim.data)
        tcp = sim.arm.ee_pos()
        parts = [ArmPart(**p) for p in sim.arm_parts()]  # the message validates them
        assert 1 <= len(parts) <= 16
        bodies = {sim.model.body(n).id for n in ARM_PART_BODIES}
        for g in range(sim.model.ngeom):
            if sim.model.geom_bodyid[g] not in bodies or sim.model.geom_contype[g] == 0:
                continue
            pts = _geom_points(sim.model, sim.data, g) - tcp
            inside = np.zeros(len(pts), bool)
            for p in parts:
                inside |= _dist_to_segment(pts, p.a, p.b) <= p.radius + 1e-9
            assert inside.all(), f"geom {g} ({sim.model.body(sim.model.geom_bodyid[g]).name}) not covered"
    sim.reset(3)


def test_scene_id_changes_per_episode_and_when_the_arm_moves(sim):
    p = RobotSimParams(task="pick_place", obstacles=True, arm_tolerance_m=0.02)
    runner = EpisodeRunner(sim, p, StackConfig(), ExecutorConfig(), None, threading.Event())
    s1 = runner.scene(new=True)
    assert s1.arm and s1.obstacles
    assert runner.scene().scene_id == s1.scene_id  # nothing moved
    q = sim.arm.q.copy()
    q[3] += 0.02  # the elbow: the forearm moves about a centimetre relative to the TCP
    sim.arm.set_joints(q, gripper=1.0)
    mujoco.mj_forward(sim.model, sim.data)
    moved = max(
        max(np.abs(x.a - y.a).max(), np.abs(x.b - y.b).max())
        for x, y in zip(s1.arm, [ArmPart(**d) for d in sim.arm_parts()])
    )
    small = runner.scene()
    assert (small.scene_id != s1.scene_id) == (moved > 0.02), moved
    q[3] += 0.3
    sim.arm.set_joints(q, gripper=1.0)
    mujoco.mj_forward(sim.model, sim.data)
    big = runner.scene()
    assert big.scene_id > s1.scene_id
    assert runner.scene(new=True).scene_id > big.scene_id
    off = EpisodeRunner(sim, p.model_copy(update={"arm_model": False}), StackConfig(), ExecutorConfig(), None, None)
    assert off.scene(new=True).arm == []
    # the message round-trips through the codec
    back = decode(encode(big), Scene)
    assert [x.name for x in back.arm] == [x.name for x in big.arm]
    assert all(np.array_equal(x.a, y.a) for x, y in zip(back.arm, big.arm))
    # the parts after the last joint turn with the hand; the scene says in which orientation
    assert {x.name for x in big.arm if x.rigid} == {"link7", "hand", "finger_l_body", "finger_r_body"}
    np.testing.assert_allclose(rot6d_to_matrix(back.tcp_rot6d), rot6d_to_matrix(sim.read_state().ee_rot6d), atol=1e-6)
    assert off.scene(new=True).tcp_rot6d is None
    with pytest.raises(ValueError, match="tcp_rot6d"):
        big.model_validate({**big.model_dump(), "tcp_rot6d": np.array([1.0, 0, 0, 1.0, 0, 0])})
    sim.reset(3)


@pytest.mark.parametrize(
    "bad",
    [
        {"a": [0, 0, np.nan], "b": [0, 0, 0.1], "radius": 0.05},
        {"a": [0, 0, 0], "b": [0, 0, 2.0], "radius": 0.05},  # beyond any arm's reach
        {"a": [0, 0, 0], "b": [0, 0, 0.1], "radius": 0.0},
        {"a": [0, 0, 0], "b": [0, 0, 0.1], "radius": float("inf")},
    ],
)
def test_arm_part_values_are_checked(bad):
    with pytest.raises(ValidationError):
        ArmPart(name="x", **bad)


def test_contact_onsets_are_counted_per_body(sim):
    sim.reset(3)
    # move the pillar onto the wrist: the next step's contacts name the wrist's bodies
    wrist = sim.data.xpos[sim.model.body("link6").id].copy()
    sim.task.set_static("obstacle0", wrist)
    mujoco.mj_forward(sim.model, sim.data)
    sim.command(sim.read_state().as_action())
    sim.advance()
    assert sim.collisions == 1
    assert "link6" in sim.collisions_by_body
    assert all(b in ARM_PART_BODIES or b.startswith("link") for b in sim.collisions_by_body)
    assert sim.contact_onsets and all(k == 0 for k, _ in sim.contact_onsets)  # the episode's tick 0
    assert {b for _, b in sim.contact_onsets} == set(sim.collisions_by_body)
    sim.advance()  # still touching: no new onset
    assert sim.collisions == 1 and sim.collisions_by_body["link6"] == 1
    assert len(sim.contact_onsets) == sum(sim.collisions_by_body.values())
    sim.reset(3)


def test_the_planner_takes_the_simulators_arm_within_its_caps(sim):
    # what the planner service builds from the scene: its own model and the policy filter's
    import dataclasses

    from services.planner.collision import Scene as CollisionScene
    from services.planner.collision import SceneParams

    sp = SceneParams()
    for params in (sp, dataclasses.replace(sp, r_ee=0.08, s_m=0.0)):
        sc = CollisionScene(sim.obstacles(), params, arm=sim.arm_parts())
        assert 1 < len(sc.arm_offsets) <= params.max_arm_spheres + 1
