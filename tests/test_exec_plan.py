"""The committed plan alone: the splice of a few chunks, values between steps, spans, pruning."""

from __future__ import annotations

import numpy as np

from common.exec_config import ExecutorConfig
from common.exec_intake import Arrival
from common.exec_plan import CommittedPlan
from common.exec_requests import Pending
from common.exec_types import Request
from common.trajectory import Trajectory

CFG = ExecutorConfig()  # T_p 16, T_f 4, usable 15


def chunk(t: int, tag: float, T_p: int = 16) -> np.ndarray:
    """Action for absolute step k: x = k / 100, y = tag."""
    a = np.zeros((T_p, 10))
    a[:, 0] = (t + np.arange(T_p)) / 100.0
    a[:, 1] = tag
    return a


def arrival(rid: int, t: int, acts=None, traj=None) -> Arrival:
    return Arrival(rid, t, acts, traj, np.array([0.1, 0.2, 0.3]), {"rid": rid}, float(t))


def test_splice_replaces_everything_from_the_effect_step():
    plan = CommittedPlan()
    r0 = plan.commit(arrival(0, 0, chunk(0, 1.0)), 0, None, CFG)
    assert r0.accepted and r0.delta == 0 and r0.committed is None and sorted(plan.values) == list(range(16))
    r1 = plan.commit(arrival(1, 5, chunk(5, 2.0)), 8, None, CFG)
    assert r1.delta == 3 and r1.committed[:, 1].tolist() == [1.0] * 4  # steps 5..8 before the splice
    assert r1.new[:, 0].tolist() == [0.05, 0.06, 0.07, 0.08]
    assert [plan.values[k][1] for k in range(9)] == [1.0] * 8 + [2.0]
    assert [plan.chunk_of[k] for k in (7, 8, 20)] == [0, 1, 1] and max(plan.values) == 20
    assert plan.ever_committed and plan.spliced and plan.newest == 1 and plan.goal.tolist() == [0.1, 0.2, 0.3]
    assert plan.slice(6, 4)[:, 1].tolist() == [1.0, 1.0, 2.0, 2.0] and plan.slice(18, 4) is None


def test_a_stale_chunk_is_recorded_and_not_spliced():
    plan = CommittedPlan()
    plan.commit(arrival(0, 0, chunk(0, 1.0)), 0, None, CFG)
    rec = plan.commit(arrival(1, 2, chunk(2, 2.0)), 18, None, CFG)  # δ 16 > usable 15
    assert not rec.accepted and rec.delta == 16 and plan.newest == 0
    assert all(v[1] == 1.0 for v in plan.values.values())


def test_the_boundary_takes_the_condition_and_the_plan_at_request_time():
    plan = CommittedPlan()
    req = Request(4, 0, 30, np.zeros((2, 5), np.float32), {}, None, 45)
    cond = np.full((4, 10), 7.0)
    rec = plan.commit(arrival(4, 30, chunk(30, 1.0)), 31, Pending(req, cond, cond + 1), CFG)
    # nothing committed at 30..33 any more (pruned, say): the plan aligned with the request is used
    assert rec.condition.tolist() == cond.tolist() and rec.committed.tolist() == (cond + 1).tolist()
    assert rec.meta == {"rid": 4} and rec.arrival_step_time == 30.0 and not rec.refined


def test_values_interpolate_linearly_between_steps_and_stop_at_a_gap():
    plan = CommittedPlan()
    plan.commit(arrival(0, 0, chunk(0, 1.0)), 0, None, CFG)
    v, c = plan.value(2.25)
    assert c == 0 and np.isclose(v[0], 0.0225)
    assert plan.value(15.0)[0] is not None and plan.value(15.5) == (None, -1)
    assert plan.ahead(-0.5) and not plan.ahead(15.5)
    assert plan.rows(13, 10).shape == (3, 10) and plan.rows(40, 3).shape == (0, 10)


def test_a_refined_chunk_is_followed_as_its_trajectory_from_its_own_start():
    plan = CommittedPlan()
    plan.commit(arrival(0, 0, chunk(0, 1.0)), 0, None, CFG)
    kp = chunk(4, 2.0)[:6]
    kp[:, 2] = [0, 1, 0, 1, 0, 1]  # cubic: between steps it is not the linear interpolation
    traj = Trajectory.from_keypoints(6.0, kp, kind="cubic")
    rec = plan.commit(arrival(1, 4, None, traj), 5, None, CFG)
    assert rec.refined and rec.effect_step == 6 and rec.delta == 2  # never before t0
    assert sorted(k for k, c in plan.chunk_of.items() if c == 1) == list(range(6, 12))
    v, c = plan.value(7.5)
    assert c == 1 and np.allclose(v, traj.evaluate(7.5))
    v, c, prev = plan.value_and_previous(7.5, 0.1)
    assert np.allclose(prev, traj.evaluate(7.4)) and np.allclose(v, traj.evaluate(7.5))
    assert plan.value_and_previous(6.05, 0.1)[2] is None  # before the span: no previous value from it
    assert plan.trajectory_of(1) is traj and plan.trajectory_of(0) is None
    assert np.allclose(plan.pva(8), traj.evaluate_pva(8.0))
    # a newer plain chunk cuts the span at its effect step
    plan.commit(arrival(2, 7, chunk(7, 3.0)), 9, None, CFG)
    assert plan.value(8.5)[1] == 1 and plan.value(9.0)[1] == 2 and plan.spans[0].end == 9.0
    # the state at a step is the chunk's in force there, though the older trajectory covers it
    assert np.allclose(plan.pva(10)[0], plan.values[10]) and not np.allclose(plan.pva(10), traj.evaluate_pva(10.0))


def test_pva_from_committed_actions_is_backward_differences():
    plan = CommittedPlan()
    plan.commit(arrival(0, 0, chunk(0, 1.0)), 0, None, CFG)
    pva = plan.pva(5)
    assert np.isclose(pva[0, 0], 0.05) and np.isclose(pva[1, 0], 0.01) and np.isclose(pva[2, 0], 0.0)
    assert plan.pva(30) is None


def test_prune_keeps_two_past_steps_and_clear_drops_all():
    plan = CommittedPlan()
    plan.commit(arrival(0, 0, chunk(0, 1.0)), 0, None, CFG)
    plan.prune(6)
    assert min(plan.values) == 4 and min(plan.chunk_of) == 4
    plan.clear()
    assert not plan.values and not plan.chunk_of and not plan.spans and plan.value(8.0) == (None, -1)


def test_a_late_refined_answer_is_joined_to_the_plan_in_force():
    """An answer whose trajectory starts at step 6 (its announced step) but arrives for step 8 is
    joined C² to the plan in force at 8 and becomes its own trajectory after the blend; with the
    join off it jumps there."""
    first = Trajectory.from_keypoints(0.0, chunk(0, 1.0), kind="cubic")  # y = 1 throughout
    kp = chunk(4, 1.0)[2:14]
    kp[:, 1] = 1.0 + 0.02 * np.arange(12)  # a new chunk that heads off in y from step 6
    late = Trajectory.from_keypoints(6.0, kp, kind="cubic")
    for steps, joined in ((4.0, True), (0.0, False)):
        cfg = ExecutorConfig(late_join_steps=steps)
        plan = CommittedPlan()
        plan.commit(arrival(0, 0, None, first), 0, None, cfg)
        req = Request(1, 0, 4, np.zeros((2, 1), np.float32), {}, None, 19, effect_step=6)
        rec = plan.commit(arrival(1, 4, None, late), 8, Pending(req, None, None), cfg)
        assert rec.accepted and rec.effect_step == 8
        here = first.evaluate_pva(8.0)
        got = plan.spans[-1].traj.evaluate_pva(8.0)
        if joined:
            np.testing.assert_allclose(got, here, atol=1e-12)
            t = np.linspace(12.0, late.t_end, 20)  # after the blend: the answer itself
            np.testing.assert_allclose(plan.spans[-1].traj.evaluate(t), late.evaluate(t), atol=1e-12)
            assert np.allclose(plan.values[9], plan.spans[-1].traj.evaluate(9.0))
        else:
            assert abs(got[0, 1] - here[0, 1]) > 0.03
    for pending in (
        None,
        Pending(Request(1, 0, 4, np.zeros((2, 1), np.float32), {}, None, 19, effect_step=7), None, None),
    ):
        plan = CommittedPlan()
        plan.commit(arrival(0, 0, None, first), 0, None, ExecutorConfig())
        plan.commit(arrival(1, 4, None, late), 8, pending, ExecutorConfig())
        assert plan.spans[-1].traj is late


def test_a_late_join_that_would_leave_the_value_bound_is_not_made():
    """Joining a wild late answer (values within the bound, derivatives huge) overshoots the
    intake's value bound that ExecState relies on: it is then spliced as it is."""
    first = Trajectory.from_keypoints(0.0, chunk(0, 1.0), kind="cubic")
    kp = chunk(4, 1.0)[2:14]
    kp[:, 2] = np.where(np.arange(12) % 2, 9.5, -9.5)  # zig-zag at the bound
    late = Trajectory.from_keypoints(6.0, kp, kind="cubic")
    req = Request(1, 0, 4, np.zeros((2, 1), np.float32), {}, None, 19, effect_step=6)
    plan = CommittedPlan()
    plan.commit(arrival(0, 0, None, first), 0, None, CFG)
    plan.commit(arrival(1, 4, None, late), 7, Pending(req, None, None), CFG)
    assert all(np.abs(v).max() <= CFG.action_abs_max for v in plan.values.values())
