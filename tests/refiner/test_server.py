"""Refiner service: the splice start state, and the real process over a router."""

from __future__ import annotations

import numpy as np

from common.config import StackConfig
from common.messages import ExecChunk, ExecState, PlannedChunk
from common.messages import TrajectoryMsg
from services.refiner.server import RefinerService
from tests.conftest import wait_until


def planned(rid: int = 1, obs_step: int = 0, speed: float = 0.01) -> PlannedChunk:
    a = np.zeros((16, 10), np.float32)
    a[:, 0] = 0.5 + speed * np.arange(16)
    a[:, 2] = 0.2
    a[:, 3] = a[:, 7] = a[:, 9] = 1.0
    return PlannedChunk(
        request_id=rid,
        episode=0,
        obs_step=obs_step,
        actions=a,
        goal=a[-1, :3].copy(),
        variant="la_cfg",
        model_id="m",
        inference_ms=1.0,
        source="policy",
        trigger="none",
        plan_ms=0.0,
    )


def test_refined_chunk_starts_on_the_committed_state():
    svc = RefinerService(StackConfig(), {})
    prev = svc.process(planned(1, 0, 0.01), None)[0]
    prev_traj = prev.trajectory.to_trajectory()
    st = ExecState(
        episode=0,
        step=4,
        ee_pos=np.array([0.54, 0, 0.2]),
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=1.0,
        committed_start_step=4,
        committed=prev_traj.evaluate(np.arange(4, 10.0)).astype(np.float32),
        committed_traj=TrajectoryMsg.from_trajectory(prev_traj),
        active_chunk=1,
        delta_last=0,
        t_d=1,
    )
    msg, outcome = svc.process(planned(2, 3, 0.012), st)
    assert outcome in ("ok", "bounds_violated") and not msg.refine_failed
    new = msg.trajectory.to_trajectory()
    assert new.t0 == 5  # the step after the executor's current one
    np.testing.assert_allclose(new.evaluate_pva(5.0), prev_traj.evaluate_pva(5.0), atol=1e-9)  # C² splice


def test_announced_effect_step_fixes_the_splice_whatever_state_was_seen():
    # stepped clock: the executor announces t + d, so the splice does not depend on which
    # exec/state the refiner happened to have (the source of run-to-run differences before)
    svc = RefinerService(StackConfig(), {})
    prev = svc.process(planned(1, 0, 0.01), None)[0].trajectory.to_trajectory()
    starts = []
    for seen in (3, 4, 6):
        st = ExecState(
            episode=0,
            step=seen,
            ee_pos=np.array([0.54, 0, 0.2]),
            ee_vel=np.zeros(3),
            ee_acc=np.zeros(3),
            gripper=1.0,
            committed_start_step=seen,
            committed=prev.evaluate(np.arange(seen, seen + 6.0)).astype(np.float32),
            committed_traj=TrajectoryMsg.from_trajectory(prev),
            active_chunk=1,
            delta_last=3,
            t_d=3,
        )
        chunk = planned(2, 3, 0.012).model_copy(update={"effect_step": 6})
        msg = svc.process(chunk, st)[0]
        assert msg.effect_step == 6
        starts.append(msg.trajectory.to_trajectory())
    assert all(t.t0 == 6 for t in starts)
    for t in starts[1:]:
        np.testing.assert_allclose(t.coeffs, starts[0].coeffs, atol=1e-12)
    # without the announcement the newest state decides (realtime)
    assert planned(2, 3).splice_step(st, 1) == 7


def test_first_chunk_starts_at_the_commanded_hold_whatever_state_was_seen():
    # before an episode's first chunk nothing is committed: the chunk starts at the executor's
    # hold command, not at the measured pose, which settles between the states a service may see
    svc = RefinerService(StackConfig(), {})
    hold = np.array([0.5, 0.0, 0.2])
    starts = []
    for seen, settle in ((0, 0.0), (2, 3e-4)):
        st = ExecState(
            episode=1,
            step=seen,
            ee_pos=hold + settle,
            ee_vel=np.full(3, settle),
            ee_acc=np.zeros(3),
            gripper=1.0,
            committed_start_step=seen,
            committed=np.zeros((0, 10), np.float32),
            active_chunk=-1,
            delta_last=-1,
            t_d=3,
            cmd_pos=hold,
            cmd_vel=np.zeros(3),
            cmd_acc=np.zeros(3),
        )
        chunk = planned(1, 0, 0.01).model_copy(update={"episode": 1, "effect_step": 3})
        starts.append(svc.process(chunk, st)[0].trajectory.to_trajectory())
    np.testing.assert_allclose(starts[0].evaluate_pva(3.0)[:, :3], [hold, np.zeros(3), np.zeros(3)], atol=1e-12)
    np.testing.assert_array_equal(starts[0].coeffs, starts[1].coeffs)
    # a state of the previous episode is not used: its pose says nothing about this one
    old = st.model_copy(update={"episode": 0, "cmd_pos": np.array([0.3, 0.3, 0.3])})
    chunk = planned(1, 0, 0.01).model_copy(update={"episode": 1, "effect_step": 3})
    assert not np.allclose(svc.process(chunk, old)[0].trajectory.to_trajectory().evaluate(3.0)[:3], [0.3, 0.3, 0.3])


def test_announced_start_wins_over_any_state():
    svc = RefinerService(StackConfig(), {})
    pva = np.zeros((3, 10))
    pva[0, :3] = [0.52, 0.01, 0.21]
    pva[1, 0] = 0.004  # m/step
    pva[0, 3] = pva[0, 7] = pva[0, 9] = 1.0
    chunk = planned(4, 3, 0.01).model_copy(update={"effect_step": 6, "effect_pva": pva})
    stale = ExecState(
        episode=0,
        step=1,
        ee_pos=np.array([0.3, 0.2, 0.1]),
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=1.0,
        committed_start_step=1,
        committed=np.zeros((0, 10), np.float32),
        active_chunk=-1,
        delta_last=-1,
        t_d=3,
    )
    for st in (None, stale):
        tr = svc.process(chunk, st)[0].trajectory.to_trajectory()
        np.testing.assert_allclose(tr.evaluate_pva(6.0)[:2, :3], pva[:2, :3], atol=1e-9)


def test_refined_plan_reaches_far_enough_for_the_next_shifted_condition():
    # The next request comes T_a - T_d steps later and reads A^c (T_f steps, shifted by up to
    # delta_max) from this plan: the refined trajectory must cover it, or shifted conditions
    # silently vanish (the policy then runs unconditioned).
    cfg = StackConfig()
    svc = RefinerService(cfg, {})
    tm = cfg.timing
    st = ExecState(
        episode=0,
        step=0,
        ee_pos=np.array([0.5, 0, 0.2]),
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=1.0,
        committed_start_step=0,
        committed=np.zeros((0, 10), np.float32),
        active_chunk=-1,
        delta_last=-1,
        t_d=1,
    )
    msg, _ = svc.process(planned(1, 0), st)
    traj = msg.trajectory.to_trajectory()
    t_d, delta_max = 1, 4
    next_request = tm.T_a - t_d
    assert traj.t_end >= next_request + delta_max + tm.T_f - 1


def test_too_late_chunk_passes_through_flagged():
    svc = RefinerService(StackConfig(), {})
    st = ExecState(
        episode=0,
        step=30,
        ee_pos=np.array([0.5, 0, 0.2]),
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=1.0,
        committed_start_step=30,
        committed=np.zeros((0, 10), np.float32),
        active_chunk=1,
        delta_last=0,
        t_d=1,
    )
    msg, outcome = svc.process(planned(3, 0), st)
    assert outcome == "too_late" and msg.refine_failed and msg.trajectory is None
    np.testing.assert_array_equal(msg.samples, planned(3, 0).actions)


def test_service_refines_over_zenoh_and_survives_garbage(serve):
    sp = serve("refiner", {"refiner": {"params": {"mode": "minco"}}})
    got: list[ExecChunk] = []
    sp.probe.subscribe(ExecChunk, got.append)
    pub = sp.probe.publisher(PlannedChunk)
    for b in (b"", b"\x93\x01\x02", b"x" * 5000):
        sp.probe.session.put(sp.probe.key(PlannedChunk.TOPIC), b)
    assert wait_until(lambda: (pub.put(planned(5, 0)), len(got) >= 1)[1], 15)
    assert got[0].request_id == 5 and got[0].trajectory is not None and not got[0].refine_failed
    assert wait_until(lambda: sp.counter("rejected/chunk/planned") == 3, 5)
    assert sp.proc.poll() is None


def test_a_late_chunk_of_the_last_episode_keeps_the_new_episodes_state(serve):
    # the executor's last request of an episode can be answered after the next episode began;
    # refining that late chunk must not make the service forget the new episode's state (the
    # only one before its first chunk: the executor waits for that chunk), or the first chunk
    # starts off the hold
    sp = serve("refiner", {"refiner": {"params": {"mode": "minco"}}})
    got: list[ExecChunk] = []
    sp.probe.subscribe(ExecChunk, got.append)
    chunk_pub = sp.probe.publisher(PlannedChunk)
    state_pub = sp.probe.publisher(ExecState)
    hold = np.array([0.45, 0.05, 0.25])
    st = ExecState(
        episode=1,
        step=0,
        ee_pos=hold + 0.01,
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=1.0,
        committed_start_step=0,
        committed=np.zeros((0, 10), np.float32),
        active_chunk=-1,
        delta_last=-1,
        t_d=3,
        cmd_pos=hold,
        cmd_vel=np.zeros(3),
        cmd_acc=np.zeros(3),
    )
    late = planned(7, 100).model_copy(update={"effect_step": 103})
    # the late chunk goes first; the state is sent until it arrives ahead of that chunk's answer
    assert wait_until(lambda: (state_pub.put(st), chunk_pub.put(late), len(got) >= 1)[2], 15)
    first = planned(8, 0).model_copy(update={"episode": 1, "effect_step": 3})
    assert wait_until(lambda: (chunk_pub.put(first), any(m.episode == 1 for m in got))[1], 15)
    msg = next(m for m in got if m.episode == 1)
    np.testing.assert_allclose(msg.trajectory.to_trajectory().evaluate(3.0)[:3], hold, atol=1e-9)


def test_acceleration_headroom_leaves_part_of_a_max_to_the_executor():
    """``acc_headroom`` plans realtime chunks (those with a time budget) below a_max: a chunk that
    starts at rest and has to reach 0.3 m/s within a few steps rides the reduced bound, not
    a_max; a stepped chunk (no budget) plans up to a_max by default."""
    from services.refiner.server import RefinerParams, refine_params

    cfg = StackConfig()
    a_max = cfg.limits.a_max
    assert refine_params(cfg, RefinerParams()).acc_max == a_max
    assert refine_params(cfg, RefinerParams(), realtime=True).acc_max == 0.8 * a_max
    assert refine_params(cfg, RefinerParams(acc_headroom_stepped=0.1)).acc_max == 0.9 * a_max
    peaks = {}
    for budget in (None, 800.0):
        svc = RefinerService(cfg, {})
        chunk = planned(1, 0, 0.03).model_copy(update={"budget_ms": budget})
        msg, outcome = svc.process(chunk, None)
        assert outcome == "ok" and not msg.refine_failed
        traj = msg.trajectory.to_trajectory()
        t = np.linspace(traj.t0, traj.t_end, 2000)
        acc = traj.evaluate(t, 2)[:, 0:3] / cfg.timing.dt**2  # m/s² (step time → seconds)
        peaks[budget] = float(np.abs(acc).max())
    assert peaks[800.0] <= 0.8 * a_max * (1 + 1e-6)
    assert peaks[None] > 0.8 * a_max  # the chunk does need more than the reduced bound
