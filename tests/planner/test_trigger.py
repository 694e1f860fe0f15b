import numpy as np
import pytest

from services.planner.collision import Scene
from services.planner.ego import EgoParams, plan
from services.planner.trigger import GoalTrigger, TriggerParams, build_planned_chunk, needs_planning
from tests.planner import SPHERE_5CM

BOX = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.05, 0.08, 0.08]}]
START = np.array([0.3, 0.0, 0.3])
GOAL = np.array([0.7, 0.0, 0.3])


def _policy_chunk(T=16, seed=0):
    rng = np.random.default_rng(seed)
    c = np.zeros((T, 10))
    c[:, :3] = START + np.linspace(0, 1, T)[:, None] * (GOAL - START)
    c[:, 3:9] = rng.normal(size=(T, 6))
    c[:, 9] = rng.uniform(size=T)
    return c


def test_needs_planning_reasons():
    sc = Scene(BOX)
    assert needs_planning(sc, START, GOAL, 0.15)[:2] == (True, "los_blocked")
    free = Scene([])
    assert needs_planning(free, START, GOAL, 0.15)[:2] == (True, "far_goal")
    do, reason, d, los = needs_planning(free, START, START + [0.1, 0, 0], 0.15)
    assert (do, reason, los) == (False, "near_goal", True) and d == pytest.approx(0.1)
    # near but blocked still plans
    wall = Scene([{"kind": "box", "pos": [0.35, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.005, 0.1, 0.1]}])
    assert needs_planning(wall, START, START + [0.1, 0, 0], 0.15)[:2] == (True, "los_blocked")


def test_build_planned_chunk_takes_orientation_and_gripper_from_policy():
    r = plan(START, GOAL, Scene(BOX))
    pc = _policy_chunk()
    ch = build_planned_chunk(r, 0.3, pc, dt=0.1, lead_steps=1)
    assert ch.shape == (16, 10)
    assert np.array_equal(ch[:, 3:], pc[:, 3:])
    assert np.allclose(ch[:, :3], r.position_at(0.3 + 0.1 * (np.arange(16) + 1)))
    late = build_planned_chunk(r, r.duration + 1.0, pc)
    assert np.allclose(late[:, :3], GOAL)  # held at the goal after the plan ends


def test_state_machine_transitions():
    sc = Scene(BOX)
    tr = GoalTrigger()
    pc = _policy_chunk()
    o = tr.step(0.0, START, GOAL, sc, pc)
    assert (o.source, o.reason, o.replanned, o.replan_cause) == ("planner", "los_blocked", True, "new")
    assert np.array_equal(o.chunk[:, 3:9], pc[:, 3:9])
    assert np.all(o.chunk[:, 9] == pc[0, 9])  # the gripper is held while the plan drives
    assert sc.signed_distance(o.chunk[:, :3]).min() >= sc.params.clearance - 1e-9
    first_plan = tr.plan
    # Follow the plan: kept across cycles, no re-plan.
    p = o.chunk[1, :3]  # the hand where the plan is at the cycle's time
    o2 = tr.step(0.1, p, GOAL + [0.01, 0.0, 0.0], sc, pc)
    assert (o2.source, o2.reason, o2.replanned) == ("planner", "keep_plan", False)
    assert tr.plan is first_plan
    assert np.allclose(o2.chunk[:, :3], first_plan.position_at(0.1 + 0.1 * (np.arange(16) + tr.params.lead_steps)))
    # Goal moves by more than the tolerance: re-plan from the kept plan's state.
    o3 = tr.step(0.2, o2.chunk[1, :3], GOAL + [0.0, 0.1, 0.0], sc, pc)
    assert o3.replanned and o3.replan_cause == "goal_moved" and o3.source == "planner"
    assert np.allclose(tr.plan.spline.evaluate(0.0, 1), first_plan.velocity_at(0.2))
    # A new obstacle on the kept plan: re-plan.
    rest = tr.plan.position_at(0.6)
    sc2 = Scene(BOX + [{"kind": "sphere", "pos": rest.tolist(), "quat": [1, 0, 0, 0], "size": [0.03]}])
    o4 = tr.step(0.3, o3.chunk[0, :3], GOAL + [0.0, 0.1, 0.0], sc2, pc)
    assert o4.replanned and o4.replan_cause == "plan_collides"
    if o4.source == "planner":
        assert sc2.signed_distance(tr.plan.spline.evaluate(np.linspace(0, tr.plan.duration, 500))).min() >= 0.08 - 1e-9
    # Near the goal with a free line of sight: back to the policy.
    o5 = tr.step(5.0, GOAL - [0.05, 0.0, 0.0], GOAL, sc, pc)
    assert (o5.source, o5.reason) == ("policy", "near_goal") and np.array_equal(o5.chunk, pc)
    assert tr.plan is None


def test_far_goal_without_obstacles_plans():
    tr = GoalTrigger()
    o = tr.step(0.0, START, GOAL, Scene([]), _policy_chunk())
    assert (o.source, o.reason) == ("planner", "far_goal")


def test_plan_expired_replans():
    tr = GoalTrigger()
    sc = Scene([])
    o = tr.step(0.0, START, GOAL, sc, _policy_chunk())
    # The robot did not follow the plan at all: once the plan has run out, plan again.
    o2 = tr.step(o.plan.duration + 0.5, START, GOAL, sc, _policy_chunk())
    assert o2.replanned and o2.replan_cause == "plan_expired"


def test_failure_passes_policy_chunk_through_flagged():
    sc = Scene(BOX)
    tr = GoalTrigger()
    pc = _policy_chunk()
    o = tr.step(0.0, START, np.array([0.5, 0.0, 0.3]), sc, pc)  # goal inside the box
    assert o.source == "policy" and o.reason == "plan_failed" and o.flagged
    assert o.plan_reason == "goal_blocked"
    assert np.array_equal(o.chunk, pc)
    assert tr.plan is None


def test_bad_input():
    tr = GoalTrigger()
    with pytest.raises(ValueError, match="policy_chunk"):
        tr.step(0.0, START, GOAL, Scene([]), np.zeros((16, 9)))
    with pytest.raises(ValueError, match="p_ee"):
        tr.step(0.0, [0, 0], GOAL, Scene([]), _policy_chunk())
    with pytest.raises(ValueError, match="d_th"):
        TriggerParams(d_th=0)


def test_goal_touching_an_obstacle_is_handed_back_once_near():
    # a grasp 3 cm above the box top: no sphere of radius r_ee reaches it, so the line of sight
    # is tested to the nearest point clear of the box; near it, the policy takes over
    from services.planner.trigger import needs_planning

    sc = Scene(BOX, SPHERE_5CM)
    goal = np.array([0.5, 0.0, 0.3 + 0.08 + 0.03])
    assert not sc.line_of_sight(goal + [0.0, 0.0, 0.1], goal)
    do_plan, reason, _, los = needs_planning(sc, goal + [0.0, 0.0, 0.1], goal, 0.15)
    assert not do_plan and reason == "near_goal" and los
    # from the far side of the box the line is still blocked
    assert needs_planning(sc, np.array([0.5, 0.0, 0.12]), goal, 0.3)[1] == "los_blocked"
    # the push is bounded by the planner's goal_push_max: with no push allowed the line is blocked
    assert needs_planning(sc, goal + [0.0, 0.0, 0.1], goal, 0.15, push_max=0.0)[1] == "los_blocked"
    tr = GoalTrigger(ego_params=EgoParams(goal_push_max=0.0))
    assert tr.step(0.0, goal + [0.0, 0.0, 0.1], goal, sc, _policy_chunk()).reason != "near_goal"


def test_gripper_held_across_kept_plans_and_released_at_the_hand_back():
    sc = Scene(BOX)
    tr = GoalTrigger()
    pc = _policy_chunk()
    pc[:, 9] = 0.0  # closed on an object
    o = tr.step(0.0, START, GOAL, sc, pc)
    opening = _policy_chunk(seed=1)
    opening[:, 9] = np.linspace(0.0, 1.0, 16)  # the policy starts opening mid-carry
    o2 = tr.step(0.1, o.chunk[0, :3], GOAL, sc, opening)
    assert o2.reason == "keep_plan" and np.all(o2.chunk[:, 9] == 0.0)
    # near the goal the policy has the gripper again
    o3 = tr.step(o.plan.duration, GOAL - [0.05, 0.0, 0.0], GOAL, sc, opening)
    assert o3.source == "policy" and np.array_equal(o3.chunk, opening)
    # and the paper's behaviour (gripper from the policy) is one switch away
    free = GoalTrigger(TriggerParams(hold_gripper=False))
    assert np.array_equal(free.step(0.0, START, GOAL, sc, opening).chunk[:, 9], opening[:, 9])


def test_finish_plan_keeps_driving_until_the_plan_rests():
    """finish_plan: inside d_th the plan keeps the hand until its end, then the policy takes over;
    without it the hand-back comes as soon as the hand is within d_th."""
    pc = _policy_chunk()
    for finish in (False, True):
        tr = GoalTrigger(TriggerParams(approach_height=0.0, finish_plan=finish))
        o = tr.step(0.0, START, GOAL, Scene([]), pc)
        assert o.source == "planner"
        dur = tr.plan.duration
        # the first time along the plan where the hand is within d_th of the goal, well before the end
        ts = np.linspace(0.0, dur, 400)
        t_in = ts[np.argmax(np.linalg.norm(tr.plan.position_at(ts) - GOAL, axis=1) < 0.15)]
        assert t_in < dur - 0.2
        o2 = tr.step(t_in, tr.plan.position_at(t_in), GOAL, Scene([]), pc)
        if not finish:
            assert (o2.source, o2.reason) == ("policy", "near_goal")
            continue
        assert (o2.source, o2.reason, o2.replanned) == ("planner", "finish_plan", False)
        assert np.allclose(o2.chunk[:, :3], tr.plan.position_at(t_in + 0.1 * (np.arange(16) + tr.params.lead_steps)))
        # a goal that moved beyond the tolerance ends the plan at once (the policy's goal wins)
        moved = GoalTrigger(TriggerParams(approach_height=0.0, finish_plan=True))
        moved.step(0.0, START, GOAL, Scene([]), pc)
        p_in = moved.plan.position_at(t_in)
        o_m = moved.step(t_in, p_in, p_in + [0.05, 0.03, 0.0], Scene([]), pc)
        assert (o_m.source, o_m.reason) == ("policy", "near_goal")
        # at the plan's end: hand back
        o3 = tr.step(dur, tr.plan.position_at(dur), GOAL, Scene([]), pc)
        assert (o3.source, o3.reason) == ("policy", "near_goal") and tr.plan is None


# A pillar across a carry, as the obstacle eval places it: ĝ inside it is blocked.
PILLAR = [{"kind": "box", "pos": [0.5, 0.0, 0.09], "quat": [1, 0, 0, 0], "size": [0.03, 0.08, 0.09]}]
HAND = np.array([0.3, 0.05, 0.13])
TARGET = np.array([0.68, 0.0, 0.03])  # the place point beyond the pillar
INSIDE = np.array([0.5, 0.0, 0.03])  # a goal head's guess between the pillar's two sides
HOLD = TriggerParams(hold_goal_s=8.0)


def test_a_blocked_goal_is_replaced_by_the_last_reachable_one():
    sc = Scene(PILLAR)
    pc = _policy_chunk()
    tr = GoalTrigger(HOLD)
    o = tr.step(0.0, HAND, TARGET, sc, pc)
    assert (o.source, o.goal_held) == ("planner", False)
    # the paper's rule (no hold, the default): the policy's chunk passes through flagged
    bare = GoalTrigger()
    bare.step(0.0, HAND, TARGET, sc, pc)
    o0 = bare.step(0.5, HAND, INSIDE, sc, pc)
    assert (o0.source, o0.plan_reason, o0.goal_held) == ("policy", "goal_blocked", False)
    # with the hold: planned toward the target, and kept while ĝ stays blocked
    o1 = tr.step(0.5, HAND, INSIDE, sc, pc)
    assert (o1.source, o1.goal_held, o1.flagged) == ("planner", True, False)
    assert np.linalg.norm(o1.plan.goal - (TARGET + [0, 0, tr.params.approach_height])) < 0.02
    assert sc.signed_distance(o1.chunk[:, :3]).min() >= sc.params.clearance - 1e-9
    o2 = tr.step(0.6, HAND, INSIDE + [0.0, 0.03, 0.0], sc, pc)
    assert (o2.source, o2.goal_held) == ("planner", True)
    # a free ĝ ends the hold at once
    free = np.array([0.3, 0.25, 0.03])
    o3 = tr.step(0.7, HAND, free, sc, pc)
    assert not o3.goal_held and o3.source == "planner" and np.allclose(tr.plan_goal, free)


def test_the_hold_ends_at_the_held_goal_and_after_its_time():
    sc = Scene(PILLAR)
    pc = _policy_chunk()
    tr = GoalTrigger(TriggerParams(hold_goal_s=2.0))
    tr.step(0.0, HAND, TARGET, sc, pc)
    assert tr.step(0.5, HAND, INSIDE, sc, pc).goal_held
    # the hand arrived near the held goal: forgotten, the blocked ĝ fails as before
    near = TARGET + [0.0, 0.0, 0.1]
    o = tr.step(1.0, near, INSIDE, sc, pc)
    assert (o.goal_held, o.source, o.plan_reason) == (False, "policy", "goal_blocked")
    assert not tr.step(1.5, HAND, INSIDE, sc, pc).goal_held  # and not held again
    # past hold_goal_s, the same
    tr.reset()
    tr.step(10.0, HAND, TARGET, sc, pc)
    assert tr.step(10.5, HAND, INSIDE, sc, pc).goal_held
    assert tr.step(12.0, HAND, INSIDE, sc, pc).goal_held
    o = tr.step(12.6, HAND, INSIDE, sc, pc)
    assert (o.goal_held, o.plan_reason) == (False, "goal_blocked")
    assert not tr.step(13.0, HAND, INSIDE, sc, pc).goal_held
    # a new episode forgets the goal: nothing to hold
    tr.reset()
    assert not tr.step(20.0, HAND, INSIDE, sc, pc).goal_held


def test_hold_goal_s_must_not_be_negative():
    with pytest.raises(ValueError, match="hold_goal_s"):
        TriggerParams(hold_goal_s=-1.0)


def test_a_held_goal_that_cannot_be_planned_to_is_dropped():
    pc = _policy_chunk()
    tr = GoalTrigger(HOLD)
    tr.step(0.0, HAND, TARGET, Scene(PILLAR), pc)
    # the scene changes: a box now covers the held goal too
    cover = {"kind": "box", "pos": list(TARGET + [0, 0, 0.06]), "quat": [1, 0, 0, 0], "size": [0.08, 0.08, 0.08]}
    sc = Scene([*PILLAR, cover])
    o = tr.step(0.5, HAND, INSIDE, sc, pc)
    assert (o.goal_held, o.flagged, o.source) == (True, True, "policy") and tr.reach_goal is None
    assert not tr.step(0.6, HAND, INSIDE, sc, pc).goal_held


def test_a_kept_plan_follows_a_hand_that_started_late():
    """The executor can start a chunk later than its step (an episode's first answer takes
    effect as if on time): the kept plan is then followed from where the hand is on it, not
    from the cycle's time, which would make its next chunk jump ahead; a hand off the plan
    altogether leaves the plan's time as it was."""
    sc = Scene(BOX)
    tr = GoalTrigger()
    pc = _policy_chunk()
    tr.step(0.0, START, GOAL, sc, pc)
    first = tr.plan
    lag = 0.4  # the hand is where the plan was 4 steps ago
    p = first.position_at(1.2 - lag)
    o2 = tr.step(1.2, p, GOAL, sc, pc)
    assert (o2.reason, o2.replanned) == ("keep_plan", False) and tr.plan is first
    assert o2.reanchored_s == pytest.approx(lag, abs=0.05)
    assert np.linalg.norm(o2.chunk[0, :3] - p) <= tr.params.reanchor_tol
    # the next cycle follows the moved start without moving it again
    o3 = tr.step(1.3, first.position_at(1.3 - o2.reanchored_s), GOAL, sc, pc)
    assert o3.reason == "keep_plan" and o3.reanchored_s == 0.0
    # off the plan (not on it at any earlier time): the plan's time is kept
    tr2 = GoalTrigger()
    tr2.step(0.0, START, GOAL, sc, pc)
    o4 = tr2.step(1.2, tr2.plan.position_at(1.2) + [0.0, 0.0, 0.05], GOAL, sc, pc)
    assert o4.reanchored_s == 0.0
    # off: the cycle's time
    tr3 = GoalTrigger(TriggerParams(reanchor_tol=0.0))
    tr3.step(0.0, START, GOAL, sc, pc)
    o5 = tr3.step(1.2, p, GOAL, sc, pc)
    assert o5.reanchored_s == 0.0 and np.allclose(o5.chunk[0, :3], tr3.plan.position_at(1.2))
