"""Planner service: the three modes on a blocked chunk, and the real process over a router."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import StackConfig
from common.messages import ArmPart, Obstacle, PlannedChunk, PolicyChunk, Scene
from services.planner.server import PlannerService
from tests.conftest import wait_until

WALL = Scene(
    scene_id=1,
    obstacles=[Obstacle(kind="box", pos=[0.5, 0, 0.15], quat=[1, 0, 0, 0], size=[0.03, 0.1, 0.15])],
    workspace_lo=[0.25, -0.45, 0.02],
    workspace_hi=[0.8, 0.45, 0.6],
)


def through_wall(rid: int = 1, goal=(0.7, 0.0, 0.15)) -> PolicyChunk:
    a = np.zeros((16, 10), np.float32)
    a[:, 0] = np.linspace(0.35, 0.65, 16)
    a[:, 2] = 0.15
    a[:, 3] = a[:, 7] = a[:, 9] = 1.0
    return PolicyChunk(
        request_id=rid,
        episode=0,
        obs_step=0,
        actions=a,
        goal=np.asarray(goal, np.float32),
        variant="la_cfg",
        model_id="m",
        inference_ms=1.0,
    )


@pytest.mark.parametrize(
    "mode,source,clear", [("none", "policy", False), ("local", "local_filter", True), ("goal", "planner", True)]
)
def test_modes_on_a_chunk_through_a_wall(mode, source, clear):
    svc = PlannerService(StackConfig(), {"mode": mode})
    svc.set_scene(WALL)
    msg, failed = svc.process(through_wall(), None)
    assert msg.source == source and not failed
    d = svc.scene.signed_distance(msg.actions[:, :3].astype(np.float64))
    assert (d.min() >= 0.05) == clear
    np.testing.assert_array_equal(msg.actions[:, 3:], through_wall().actions[:, 3:])  # orientation, gripper kept


def test_goal_inside_obstacle_passes_through_flagged():
    # the paper's goal mode: a failed plan hands the policy chunk through unchanged, flagged
    svc = PlannerService(StackConfig(), {"mode": "goal", "policy_filter_clearance": None})
    svc.set_scene(WALL)
    msg, failed = svc.process(through_wall(goal=(0.5, 0.0, 0.15)), None)
    assert failed and msg.plan_failed and msg.source == "policy"
    np.testing.assert_array_equal(msg.actions, through_wall().actions)


def test_policy_chunks_in_goal_mode_pass_the_filter():
    # by default the chunk the policy drives is still kept off the obstacle, with the hand's
    # half-width as clearance; orientation and gripper stay the policy's
    svc = PlannerService(StackConfig(), {"mode": "goal"})
    svc.set_scene(WALL)
    msg, failed = svc.process(through_wall(goal=(0.5, 0.0, 0.15)), None)
    assert failed and msg.source == "local_filter" and msg.trigger.startswith("plan_failed")
    d = svc.scene.signed_distance(msg.actions[:, :3].astype(np.float64))
    assert d.min() >= svc.p.policy_filter_clearance - 1e-3
    np.testing.assert_array_equal(msg.actions[:, 3:], through_wall().actions[:, 3:])


def _forearm_clearance(scene, actions, a, b) -> float:
    """Least distance from the forearm's axis (a-b from each commanded TCP) to the obstacles."""
    axis = np.linspace(a, b, 20)
    return min(float(scene.signed_distance(p + axis).min()) for p in actions[:, :3].astype(np.float64))


def test_a_scene_with_arm_parts_keeps_the_forearm_clear_and_rebuilds_on_a_new_id():
    # a chunk passing 0.2 m beyond the wall and 0.12 m above the table: a forearm trailing
    # 0.4 m back towards the base sweeps through the wall unless the planner knows of it
    a = through_wall().actions.copy()
    a[:, 0], a[:, 1], a[:, 2] = 0.72, np.linspace(-0.3, 0.3, 16), 0.12
    chunk = through_wall().model_copy(update={"actions": a, "goal": np.array([0.72, 0.3, 0.12], np.float32)})
    fa, fb, r = np.array([-0.40, 0.0, 0.15]), np.array([-0.08, 0.0, 0.21]), 0.055
    forearm = [ArmPart(name="link4", a=fa, b=fb, radius=r)]
    svc = PlannerService(StackConfig(), {"mode": "goal"})
    svc.set_scene(WALL)
    bare = svc.scene
    msg, _ = svc.process(chunk, None)
    assert _forearm_clearance(bare, msg.actions, fa, fb) < r  # the hand sphere alone lets it hit
    svc.set_scene(WALL.model_copy(update={"arm": forearm}))  # same id: the scene is kept
    assert svc.scene is bare
    svc.set_scene(WALL.model_copy(update={"scene_id": 2, "arm": forearm}))
    assert len(svc.scene.arm_offsets) > 1
    msg, failed = svc.process(chunk, None)
    assert msg.source == "planner" and not failed
    assert _forearm_clearance(bare, msg.actions, fa, fb) >= r  # the forearm stays out of the wall


def test_service_plans_over_zenoh(serve):
    sp = serve("planner", {"planner": {"params": {"mode": "goal"}}})
    got: list[PlannedChunk] = []
    sp.probe.subscribe(PlannedChunk, got.append)
    scene_pub, pub = sp.probe.publisher(Scene), sp.probe.publisher(PolicyChunk)
    sp.probe.session.put(sp.probe.key(PolicyChunk.TOPIC), b"\x00garbage")
    assert wait_until(lambda: (scene_pub.put(WALL), pub.put(through_wall()), len(got) >= 1)[2], 20)
    assert wait_until(lambda: any(m.source == "planner" for m in got), 10), [m.trigger for m in got]
    assert wait_until(lambda: sp.counter("rejected/chunk/policy") == 1, 5)


def test_goal_push_and_reanchor_come_from_the_service_params():
    svc = PlannerService(StackConfig(), {"mode": "goal", "goal_push_max": 0.12, "reanchor_tol": 0.0})
    assert svc.trigger.ego_params.goal_push_max == 0.12 and svc.trigger.params.reanchor_tol == 0.0
    assert PlannerService(StackConfig(), {"mode": "goal"}).trigger.ego_params.goal_push_max == 0.05


def test_the_filter_turns_the_hand_parts_only_when_asked_and_told_the_orientation():
    palm = ArmPart(name="hand", a=[0.0, 0.06, 0.0], b=[0.0, 0.14, 0.0], radius=0.02, rigid=True)
    told = WALL.model_copy(update={"scene_id": 2, "arm": [palm], "tcp_rot6d": np.array([1.0, 0, 0, 0, 1, 0])})
    off = PlannerService(StackConfig(), {"mode": "goal", "policy_filter_turn_hand": False})
    off.set_scene(told)
    assert off.filter_hand is None  # the measured pose only
    on = PlannerService(StackConfig(), {"mode": "goal"})  # the default
    on.set_scene(told)
    assert on.filter_hand is not None and len(on.filter_hand.pads) > 0
    on.set_scene(told.model_copy(update={"scene_id": 3, "tcp_rot6d": None}))
    assert on.filter_hand is None
    # a policy chunk still passes the filter with it and keeps its orientation and gripper
    on.set_scene(told.model_copy(update={"scene_id": 4}))
    msg, _ = on.process(through_wall(goal=(0.5, 0.0, 0.15)), None)
    assert msg.source == "local_filter"
    np.testing.assert_array_equal(msg.actions[:, 3:], through_wall().actions[:, 3:])


def test_a_stall_against_a_blocked_goal_holds_the_hand_until_the_policy_lets_go():
    svc = PlannerService(StackConfig(), {"mode": "goal"})  # the default: hold from the 4th in a row
    svc.set_scene(WALL)
    blocked = [through_wall(rid=i, goal=(0.5, 0.0, 0.15)) for i in range(1, 6)]
    msgs = [svc.process(c, None)[0] for c in blocked]
    assert [m.source for m in msgs] == ["local_filter"] * 5
    assert ["stall hold" in m.trigger for m in msgs] == [False, False, False, True, True]
    held = msgs[3].actions
    np.testing.assert_array_equal(held[:, :3], np.repeat(blocked[3].actions[:1, :3], 16, axis=0))  # where it is
    np.testing.assert_array_equal(held[:, 3:], np.repeat(blocked[3].actions[:1, 3:], 16, axis=0))
    assert svc.counters.get("stall_hold") == 2
    # a chunk the filter leaves alone ends the stall; the next blocked ones are reshaped again
    free = through_wall(rid=6, goal=(0.3, 0.3, 0.3))
    free.actions[:, 0] = 0.35
    assert "stall hold" not in svc.process(free, None)[0].trigger
    assert "stall hold" not in svc.process(through_wall(rid=7, goal=(0.5, 0.0, 0.15)), None)[0].trigger
    # so does a new episode; and 0 turns the guard off
    for i in range(8, 11):
        svc.process(through_wall(rid=i, goal=(0.5, 0.0, 0.15)), None)
    other = through_wall(rid=11, goal=(0.5, 0.0, 0.15)).model_copy(update={"episode": 1})
    assert "stall hold" not in svc.process(other, None)[0].trigger
    off = PlannerService(StackConfig(), {"mode": "goal", "policy_filter_stall_chunks": 0})
    off.set_scene(WALL)
    assert not any("stall hold" in off.process(c, None)[0].trigger for c in blocked)


def _held_state(committed: np.ndarray, gripper: float):
    """The executor's state at step 0, the hand at rest at (0.35, 0, 0.15), ``committed`` its plan."""
    from common.messages import ExecState

    return ExecState(
        episode=0,
        step=0,
        ee_pos=np.array([0.35, 0, 0.15]),
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=gripper,
        committed_start_step=0,
        committed=committed,
        active_chunk=1,
        delta_last=0,
        t_d=0,
    )


def test_a_stall_hold_keeps_the_commanded_orientation_and_gripper():
    com = np.zeros((16, 10), np.float32)
    com[:, 0], com[:, 2] = 0.35, 0.15
    com[:, 4], com[:, 6] = 1.0, -1.0  # the hand turned 90 degrees about z from the policy's actions
    com[:, 9] = 0.0  # and the gripper closed, where the policy's actions open it
    st = _held_state(com, gripper=0.0)
    svc = PlannerService(StackConfig(), {"mode": "goal"})
    svc.set_scene(WALL)
    for i in range(1, 4):
        svc.process(through_wall(rid=i, goal=(0.5, 0.0, 0.15)), st)
    msg, _ = svc.process(through_wall(rid=4, goal=(0.5, 0.0, 0.15)), st)
    assert "stall hold" in msg.trigger
    i0 = svc.splice_lead  # the actions before the splice step are the policy's, never executed
    np.testing.assert_allclose(msg.actions[i0:, :3], np.repeat(com[:1, :3], 16 - i0, axis=0), atol=1e-6)
    np.testing.assert_allclose(msg.actions[i0:, 3:], np.repeat(com[:1, 3:], 16 - i0, axis=0), atol=1e-6)


def test_the_splice_pose_falls_back_to_the_chunks_own_action_not_the_origin():
    from services.planner.server import splice_state

    c = through_wall()
    pva = np.zeros((3, 10), np.float32)
    pva[0] = c.actions[2]
    pva[1, 0] = 0.01  # 0.01 m per step
    announced = c.model_copy(update={"effect_step": 2, "effect_pva": pva})
    pose, v, a = splice_state(announced, None, 2, 0.1, c.actions[2])
    np.testing.assert_allclose(pose, c.actions[2])
    np.testing.assert_allclose(v, [0.1, 0, 0])
    # announced for another step and no state seen: at rest at the chunk's own action there
    pose, v, a = splice_state(announced, None, 3, 0.1, c.actions[3])
    np.testing.assert_allclose(pose, c.actions[3])
    assert not v.any() and not a.any()


@pytest.mark.parametrize("with_state", [False, True])
def test_an_empty_chunk_passes_through_flagged(with_state):
    st = _held_state(through_wall().actions, gripper=1.0)
    empty = through_wall().model_copy(update={"actions": np.zeros((0, 10), np.float32)})
    for mode in ("goal", "local"):
        svc = PlannerService(StackConfig(), {"mode": mode})
        svc.set_scene(WALL)
        msg, failed = svc.process(empty, st if with_state else None)
        assert failed and msg.plan_failed and len(msg.actions) == 0
