"""Executor: δ, trigger rule, A^c, splicing, limits, starvation, stale/invalid chunks."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.clock import ManualTime, RealtimeClock
from common.execution import (
    FLAG_ROT_FALLBACK,
    FLAG_STARVING,
    Executor,
    ExecutorConfig,
)
from common.geometry import rot6d_to_matrix
from common.robot import Observation, Robot, RobotState
from common.trajectory import Trajectory

LO = np.array([0.25, -0.45, 0.02])
HI = np.array([0.80, 0.45, 0.60])
ROT0 = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
START = np.array([0.5, 0.0, 0.3])


class TrackerRobot(Robot):
    """Kinematic perfect tracker: the end effector is wherever the last command put it.

    Its observation encodes how many steps' worth of ticks have passed, so tests can check which
    observation a request carries; it renders a tiny 'image' whose pixels hold the same count.
    """

    def __init__(self, pos=START, control_hz: float = 100.0, ticks_per_step: int = 10, images: bool = True):
        self.p = np.array(pos, dtype=np.float64)
        self.v = np.zeros(3)
        self.r = ROT0.copy()
        self.g = 1.0
        self.h = 1.0 / control_hz
        self.ticks = 0
        self.R = ticks_per_step
        self.images = images
        self.commands: list[np.ndarray] = []

    def read_state(self) -> RobotState:
        return RobotState(self.p.copy(), self.r.copy(), self.v.copy(), self.g)

    def observe(self) -> Observation:
        k = self.ticks / self.R
        low = np.array([k, *self.p, self.g], dtype=np.float32)
        imgs = {"ext0": np.full((4, 4, 3), int(k) % 256, dtype=np.uint8)} if self.images else {}
        return Observation(low, imgs)

    def command(self, action: np.ndarray) -> None:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (10,) or not np.all(np.isfinite(a)):
            raise ValueError("action: must be 10 finite numbers")
        self.commands.append(a.copy())
        self.target = a

    def advance(self) -> None:
        self.v = (self.target[0:3] - self.p) / self.h
        self.p = self.target[0:3].copy()
        self.r = self.target[3:9].copy()
        self.g = float(self.target[9])
        self.ticks += 1

    @property
    def is_simulated(self) -> bool:
        return True


def line_chunk(t: int, start, vel_per_step, T_p: int = 16, grip: float = 1.0) -> np.ndarray:
    """Plain chunk for steps t..t+T_p-1 on a straight line (position = start + v·(k - t))."""
    k = np.arange(T_p)[:, None]
    a = np.zeros((T_p, 10))
    a[:, 0:3] = np.asarray(start) + k * np.asarray(vel_per_step)
    a[:, 3:9] = ROT0
    a[:, 9] = grip
    return a


def tagged_chunk(t: int, rid: int, T_p: int = 16) -> np.ndarray:
    """Chunk whose action for absolute step k has x encoding k and y encoding the request id."""
    a = np.zeros((T_p, 10))
    k = t + np.arange(T_p)
    a[:, 0] = 0.3 + 0.001 * k
    a[:, 1] = 0.01 * rid
    a[:, 2] = 0.3
    a[:, 3:9] = ROT0
    a[:, 9] = 0.5
    return a


def stepped(d: int = 0, **kw) -> tuple[Executor, TrackerRobot]:
    cfg = ExecutorConfig(mode="stepped", stepped_delay=d, **kw)
    robot = TrackerRobot()
    ex = Executor(robot, cfg)
    ex.start_episode(0)
    return ex, robot


def test_stepped_requests_announce_their_effect_step():
    ex, _ = stepped(d=3)
    log: list = []
    drive_stepped(ex, 200, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    assert log and all(q.effect_step == q.obs_step + 3 for q, _ in log)
    # and the chunk took effect exactly there
    assert all(b.effect_step == b.obs_step + 3 for b in ex.boundaries if b.accepted)


def test_stepped_requests_announce_the_plan_state_at_their_effect_step():
    # only one request is in flight, so the plan at t + d is known when the request leaves:
    # the planner and refiner start there whatever exec/state they have seen
    ex, robot = stepped(d=3)
    hold = ex.state().cmd_pos.copy()
    log: list = []
    drive_stepped(ex, 200, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    first = log[0][0]
    np.testing.assert_allclose(first.effect_pva[0, :3], hold)  # nothing committed yet: the hold
    np.testing.assert_array_equal(first.effect_pva[1:, :3], 0.0)
    for (prev, _), (q, _) in zip(log, log[1:]):
        e = q.effect_step
        plan = tagged_chunk(prev.obs_step, prev.request_id)  # what is committed at e
        np.testing.assert_allclose(q.effect_pva[0], plan[e - prev.obs_step])
        np.testing.assert_allclose(q.effect_pva[1, 0], 0.001, atol=1e-12)  # x advances 1 mm per step
        np.testing.assert_allclose(q.effect_pva[2], 0.0, atol=1e-12)
    # realtime requests announce the effect step they expect (t + T_d, at least t + 1) and the
    # plan's state there; without predict_effect, nothing
    ex_rt, _, _ = manual_realtime()
    res = ex_rt.tick()
    q = res.request
    assert q is not None and q.effect_step == q.obs_step + max(ex_rt.t_d, 1) and q.effect_pva.shape == (3, 10)
    ex_rt, _, _ = manual_realtime(predict_effect=False)
    res = ex_rt.tick()
    assert res.request is not None and res.request.effect_step is None and res.request.effect_pva is None


def manual_realtime(**kw) -> tuple[Executor, TrackerRobot, ManualTime]:
    mt = ManualTime()
    cfg = ExecutorConfig(mode="realtime", **kw)
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    robot = TrackerRobot()
    ex = Executor(robot, cfg, clock=clock)
    ex.start_episode(0)
    return ex, robot, mt


def drive_stepped(ex: Executor, n_ticks: int, make_chunk, log: list | None = None) -> None:
    """Answer every request at once (stepped mode holds it until t + d)."""
    done = 0
    while done < n_ticks:
        res = ex.tick()
        if res.request is not None:
            q = res.request
            if log is not None:
                log.append((q, ex.t_d))
            ex.submit_chunk(q.request_id, q.obs_step, make_chunk(q), None, np.zeros(3), {})
        if res.advanced:
            done += 1
        elif res.request is None:  # d = 0 waits on the request's own tick, never later
            raise AssertionError("stepped executor waited although the answer was submitted")


def drive_manual(ex: Executor, n_ticks: int, latency_s, make_chunk, log: list | None = None, submit=None) -> None:
    """Realtime loop on a fake clock; each request is answered latency_s(req) seconds later (None:
    never) with make_chunk(req) as its actions, or by ``submit(req)`` when given."""
    due: list[tuple[float, object]] = []
    for _ in range(n_ticks):
        ex.clock.wait_tick(ex.next_tick)
        now = ex.clock.now()
        for item in [d for d in due if d[0] <= now]:
            due.remove(item)
            q = item[1]
            if submit is not None:
                submit(q)
            else:
                ex.submit_chunk(q.request_id, q.obs_step, make_chunk(q), None, np.zeros(3), {})
        t_d_before = ex.t_d
        res = ex.tick()
        assert res.advanced
        if res.request is not None:
            if log is not None:
                log.append((res.request, t_d_before))
            lat = latency_s(res.request)
            if lat is not None:
                due.append((now + lat, res.request))


def check_limits(
    cmds: np.ndarray,
    start: np.ndarray,
    cfg: ExecutorConfig,
    times: np.ndarray | None = None,
    t_start: float = 0.0,
    acc: bool = True,
) -> None:
    """Box, per-axis |v| <= v_max and |Δv| <= a_max·Δt between consecutive commands, gripper in
    [0, 1], orthonormal rot6d, all finite. ``times``: when each command was sent (s, the same
    clock as ``t_start``, the start hold at rest); without it, one control period apart.

    ``acc=False`` skips the acceleration bound: on a real clock a command computed and then
    sent late (the process was preempted in between) stretches one interval after the limits
    were applied, which changes the velocity measured over it; the velocity bound still holds
    (the next command is limited over the time since the late one was sent). The fake-clock
    tests check both exactly."""
    h = 1.0 / cfg.control_hz
    assert np.all(np.isfinite(cmds))
    p = np.vstack([start, cmds[:, 0:3]])
    assert np.all(p[1:] >= LO - 1e-12) and np.all(p[1:] <= HI + 1e-12)
    if times is None:
        dt = np.full(len(cmds), h)
    else:
        # the executor computes over at least 1 µs (two commands at one instant of a fake clock)
        dt = np.maximum(np.diff(np.r_[t_start, np.asarray(times, dtype=np.float64)]), 1e-6)
        assert np.all(dt > 0), "commands out of time order"
    dp = np.diff(p, axis=0)
    assert np.all(np.abs(dp) <= cfg.v_max * dt[:, None] * (1 + 1e-9) + 1e-12), np.max(np.abs(dp) / dt[:, None])
    v = np.vstack([np.zeros(3), dp / dt[:, None]])
    dv = np.diff(v, axis=0)
    if acc:
        assert np.all(np.abs(dv) <= cfg.a_max * dt[:, None] * (1 + 1e-6) + 1e-9), np.max(np.abs(dv) / dt[:, None])
    assert np.all(cmds[:, 9] >= 0.0) and np.all(cmds[:, 9] <= 1.0)
    R = rot6d_to_matrix(cmds[:, 3:9])
    np.testing.assert_allclose(cmds[:, 3:6], R[:, :, 0], atol=1e-9)
    np.testing.assert_allclose(cmds[:, 6:9], R[:, :, 1], atol=1e-9)


# =========================================================================== δ


@pytest.mark.parametrize("d", [0, 1, 2, 3, 4])
def test_delta_exact_in_stepped_mode(d):
    ex, robot = stepped(d)
    drive_stepped(ex, 10 * 60, lambda q: tagged_chunk(q.obs_step, q.request_id))
    bs = ex.boundaries
    assert len(bs) >= 5
    for b in bs:
        assert b.delta == d and b.effect_step == b.obs_step + d and b.accepted
    assert ex.t_d == d
    c = ex.counters
    assert c["chunks_accepted"] == len(bs) and c["chunks_stale"] == 0 and c["starvation_events"] == 0
    st_ = ex.state()
    assert st_.delta_last == d and st_.delta_hist[d] == len(bs) and sum(st_.delta_hist) == len(bs)


def test_stepped_mode_holds_until_the_chunk_arrives():
    ex, robot = stepped(2)
    res = ex.tick()
    q = res.request
    assert q is not None and q.obs_step == 0 and q.future_actions is None
    # steps 0 and 1 run (nothing committed yet: hold), step 2 must wait
    for _ in range(19):
        assert ex.tick().advanced
    assert ex.next_tick == 20
    for _ in range(5):
        assert not ex.tick().advanced
    assert ex.waiting_for_chunk() and ex.state().waiting
    assert ex.next_tick == 20 and robot.ticks == 20  # the simulation did not advance
    assert not ex.wait_for_chunk(timeout=0.01)
    th = threading.Thread(target=ex.submit_chunk, args=(q.request_id, 0, tagged_chunk(0, 0), None, np.zeros(3), {}))
    th.start()
    assert ex.wait_for_chunk(timeout=5.0)
    th.join()
    assert not ex.waiting_for_chunk()
    res = ex.tick()
    assert res.advanced and ex.boundaries[0].delta == 2
    np.testing.assert_allclose(ex.plan_value(2.0), tagged_chunk(0, 0)[2])


def test_stepped_d0_waits_on_the_request_tick():
    ex, robot = stepped(0)
    res = ex.tick()
    assert not res.advanced and res.request is not None and ex.waiting_for_chunk()
    q = res.request
    ex.submit_chunk(q.request_id, 0, tagged_chunk(0, q.request_id), None, np.zeros(3), {})
    res = ex.tick()
    assert res.advanced and res.request is None
    assert ex.boundaries[0].delta == 0
    # the command stream starts at rest at the robot's pose: one tick moves at most a·h²
    assert np.max(np.abs(res.command[0:3] - START)) <= 3.0 * 1e-4 + 1e-12
    assert res.command[0] < START[0]  # towards the chunk (x = 0.3)


@pytest.mark.parametrize("latency", [0.0, 0.05, 0.13, 0.25, 0.37, 0.61])
def test_delta_within_one_step_in_realtime_fake_clock(latency):
    ex, robot, mt = manual_realtime()
    drive_manual(ex, 10 * 50, lambda q: latency, lambda q: tagged_chunk(q.obs_step, q.request_id))
    bs = ex.boundaries
    assert len(bs) >= 4
    for b in bs:
        # the answer's latency in steps (the first answer's is shifted, not dropped: held)
        lat = b.delta + b.held
        assert abs(lat - latency / 0.1) <= 1.0
        # exactly: the first step whose start comes after the arrival (at least the next step)
        assert lat == max(1, math.ceil(latency / 0.1 - 1e-9))
        assert b.accepted
    assert all(b.held == 0 for b in bs[1:])


def test_delta_within_one_step_real_clock():
    """Real-time run (about 1.3 s) against a responder thread with 150 ms latency."""
    latency = 0.15
    cfg = ExecutorConfig(mode="realtime")
    robot = TrackerRobot()
    timers: list[threading.Timer] = []

    ex: Executor

    def on_request(q):
        t = threading.Timer(
            latency,
            ex.submit_chunk,
            args=(q.request_id, q.obs_step, tagged_chunk(q.obs_step, q.request_id), None, np.zeros(3), {}),
        )
        timers.append(t)
        t.start()

    ex = Executor(robot, cfg, on_request=on_request)
    ex.start_episode(0)
    t0 = time.perf_counter()
    ex.run(n_ticks=130)
    wall = time.perf_counter() - t0
    for t in timers:
        t.cancel()
    assert wall < 3.0
    bs = ex.boundaries
    assert len(bs) >= 2
    for b in bs:
        lat = b.delta + b.held  # the first answer's lateness is shifted, not dropped
        assert abs(lat - latency / cfg.dt) <= 1.0 + 0.5  # one step, plus scheduling slack
        assert lat >= 2  # cannot take effect before the answer exists
    log = ex.executed_log()
    assert len(log["t"]) == 130
    assert np.all(np.diff(log["t"]) > 0)


# =========================================================================== trigger and A^c


@pytest.mark.parametrize("d", [0, 2, 4])
def test_trigger_follows_eq4_stepped(d):
    ex, robot = stepped(d)
    log: list = []
    drive_stepped(ex, 10 * 80, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    steps = [q.obs_step for q, _ in log]
    assert steps[0] == 0
    gaps = np.diff(steps)
    # after the first answer T_d = d; the interval is T_a - T_d (here never limited by arrival)
    assert np.all(gaps == 8 - d), (steps, d)


def test_trigger_with_varying_delays_uses_percentile_estimate():
    rng = np.random.default_rng(0)
    lat = {}

    def latency(q):
        lat[q.request_id] = float(rng.choice([0.05, 0.15, 0.25, 0.45]))
        return lat[q.request_id]

    # the trigger alone: answers take effect on arrival (no announced effect step to wait for)
    ex, robot, mt = manual_realtime(td_window=5, td_percentile=90.0, predict_effect=False)
    log: list = []
    drive_manual(ex, 10 * 120, latency, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    bs = {b.request_id: b for b in ex.boundaries}
    deltas = []
    for (q_prev, _), (q, _) in zip(log[:-1], log[1:]):
        b = bs[q_prev.request_id]
        deltas.append(b.delta + b.held)  # T_d follows the latency (the first answer's is shifted)
        window = np.asarray(deltas[-5:], dtype=float)
        t_d = int(min(max(math.ceil(np.percentile(window, 90.0) - 1e-9), 0), 7))
        # eq. 4 from the answer's (shifted) step, but never two requests in flight: at the latest
        # of the trigger and the arrival
        assert q.obs_step == max(b.obs_step + 8 - t_d, b.effect_step), (b.obs_step, q.obs_step, t_d)
    assert len(log) > 10


def test_realtime_answers_wait_for_the_announced_effect_step_and_t_d_follows_arrival():
    """predict_effect: an answer that beats its request's announced step (t + T_d) takes effect
    there, one that is later takes effect on arrival; T_d comes from the arrival latency, so
    after a slow spell it falls again (from the effect steps it would stay where it was)."""
    ex, robot, mt = manual_realtime(td_window=5)
    log: list = []
    slow = set(range(0, 8))  # the first eight answers take 0.35 s (δ 4), the rest 0.05 s (δ 1)
    drive_manual(
        ex,
        10 * 120,
        lambda q: 0.35 if q.request_id in slow else 0.05,
        lambda q: tagged_chunk(q.obs_step, q.request_id),
        log,
    )
    bs = {b.request_id: b for b in ex.boundaries}
    tds = [t_d for _, t_d in log]
    assert max(tds) >= 4 and tds[-1] == 1, tds  # up with the slow spell, and down again after it
    for q, _ in log:
        b = bs.get(q.request_id)
        if b is None:
            continue
        if q.request_id in slow and q.effect_step < q.obs_step + 4:
            assert b.effect_step > q.effect_step  # late: on arrival
        else:
            assert b.effect_step == max(q.effect_step, q.obs_step + 1)  # early or on time: announced
    assert ex.counters["chunks_stale"] == 0


def test_t_d_clamped_to_t_a_minus_one():
    ex, robot = stepped(10)
    log: list = []
    drive_stepped(ex, 10 * 60, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    assert ex.t_d == 7
    steps = [q.obs_step for q, _ in log]
    # one in flight: the next request goes out when the previous answer takes effect
    assert np.all(np.diff(steps) == 10)


@pytest.mark.parametrize("shift", [0, 1, 2, 4])
def test_future_actions_are_the_committed_actions(shift):
    d = 2
    ex, robot = stepped(d, forced_shift=shift)
    log: list = []
    chunks: dict[int, np.ndarray] = {}

    def make(q):
        chunks[q.request_id] = tagged_chunk(q.obs_step, q.request_id)
        return chunks[q.request_id]

    drive_stepped(ex, 10 * 60, make, log)
    reqs = [q for q, _ in log]
    assert reqs[0].future_actions is None
    for prev, q in zip(reqs[:-1], reqs[1:]):
        t = q.obs_step
        want = chunks[prev.request_id][t - prev.obs_step + shift : t - prev.obs_step + shift + 4]
        assert q.future_actions is not None and q.future_actions.shape == (4, 10)
        assert q.future_actions.dtype == np.float32
        np.testing.assert_allclose(q.future_actions, want, atol=1e-6)
        # the tags say which steps these are: t+s .. t+s+3
        np.testing.assert_allclose(
            (q.future_actions[:, 0] - 0.3) / 0.001, np.arange(t + shift, t + shift + 4), atol=1e-3
        )
    # boundary records compare the aligned committed actions (never shifted) with the new chunk
    bs = {b.request_id: b for b in ex.boundaries}
    for prev, q in zip(reqs[:-1], reqs[1:]):
        if q.request_id not in bs:
            continue
        b = bs[q.request_id]
        t = q.obs_step
        np.testing.assert_allclose(b.committed, chunks[prev.request_id][t - prev.obs_step : t - prev.obs_step + 4])
        np.testing.assert_allclose(b.new, chunks[q.request_id][:4])
        if shift == 0:
            np.testing.assert_allclose(b.condition, b.committed)


def test_future_actions_absent_when_fewer_than_t_f_committed():
    # short chunks (T_p = 6): the previous chunk's plan runs to t_prev + 5
    ex, robot = stepped(1, T_p=6, T_a=2, T_f=4)
    log: list = []
    drive_stepped(ex, 10 * 30, lambda q: tagged_chunk(q.obs_step, q.request_id, T_p=6), log)
    # requests every T_a - T_d = 1 step: t..t+3 = t_prev+1..t_prev+4 is committed
    assert all(q.future_actions is not None for q, _ in log[1:]) and len(log) > 10
    ex2, _ = stepped(1, T_p=6, T_a=5, T_f=4)
    log2: list = []
    drive_stepped(ex2, 10 * 30, lambda q: tagged_chunk(q.obs_step, q.request_id, T_p=6), log2)
    # requests every 4 steps: t+3 = t_prev+7 lies past the committed plan, so A^c is absent
    assert all(q.future_actions is None for q, _ in log2) and len(log2) > 5


def test_observation_window():
    ex, robot = stepped(1)
    log: list = []
    drive_stepped(ex, 10 * 30, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    q0 = log[0][0]
    assert q0.observations.shape == (2, 5) and q0.observations.dtype == np.float32
    np.testing.assert_array_equal(q0.observations[0], q0.observations[1])  # repeated at start
    for q, _ in log[1:]:
        np.testing.assert_allclose(q.observations[:, 0], [q.obs_step - 1, q.obs_step])
        assert q.images["ext0"].shape == (2, 4, 4, 3) and q.images["ext0"].dtype == np.uint8
        np.testing.assert_array_equal(q.images["ext0"][:, 0, 0, 0], [q.obs_step - 1, q.obs_step])
        assert q.deadline_step == q.obs_step + 15
    assert [r.request_id for r in ex.pop_requests()] == [q.request_id for q, _ in log]
    assert ex.pop_requests() == []


# =========================================================================== splicing, following


def test_splice_replaces_plan_from_effect_step():
    ex, robot = stepped(3)
    q0 = ex.tick().request
    a0 = tagged_chunk(0, 0)
    ex.submit_chunk(q0.request_id, 0, a0, None, np.array([0.6, 0.0, 0.2]), {"source": "policy"})
    a1 = None
    while len(ex.boundaries) < 2:
        res = ex.tick()
        if res.request is not None:
            q1 = res.request
            a1 = tagged_chunk(q1.obs_step, q1.request_id) + np.r_[0, 0, 0.05, np.zeros(7)]
            ex.submit_chunk(q1.request_id, q1.obs_step, a1, None, np.zeros(3), {})
    t1 = q1.obs_step
    e = t1 + 3
    assert ex.boundaries[1].effect_step == e and ex.next_tick == e * 10 + 1  # spliced at e's start
    for k in range(e - 2, e):
        np.testing.assert_allclose(ex.plan_value(k), a0[k], atol=1e-12)
    for k in range(e, t1 + 16):
        np.testing.assert_allclose(ex.plan_value(k), a1[k - t1], atol=1e-12)
    assert ex.plan_value(t1 + 16) is None and ex.plan_value(t1 + 15.5) is None
    # between the last old step and the effect step the plan is interpolated across the splice
    np.testing.assert_allclose(ex.plan_value(e - 0.5), 0.5 * (a0[e - 1] + a1[e - t1]))
    st_ = ex.state()
    assert st_.active_chunk == q1.request_id
    assert st_.committed_start_step == st_.step == e
    np.testing.assert_allclose(st_.committed, a1[e - t1 :])
    assert ex.boundaries[0].meta == {"source": "policy"}
    np.testing.assert_allclose(ex.boundaries[0].goal, [0.6, 0.0, 0.2])
    np.testing.assert_allclose(st_.goal, [0.0, 0.0, 0.0])


def test_plain_chunk_followed_with_linear_interpolation():
    ex, robot = stepped(0)
    drive_stepped(
        ex, 10 * 40, lambda q: line_chunk(q.obs_step, START + np.array([0.005, 0, 0]) * q.obs_step, [0.005, 0.0, 0.0])
    )
    lg = ex.executed_log()
    tau = lg["tau"]
    sel = tau >= 4.0  # past the start-up acceleration
    want = START[0] + 0.005 * tau[sel]
    np.testing.assert_allclose(lg["cmd"][sel, 0], want, atol=1e-6)
    np.testing.assert_allclose(lg["ee_pos"][1:, :], lg["cmd"][:-1, 0:3])  # measured = last command


def test_refined_trajectory_followed():
    ex, robot = stepped(1)
    trajs = {}

    def make(q):
        t = q.obs_step
        k = t + np.arange(16)
        kp = np.zeros((16, 10))
        kp[:, 0] = 0.5 + 0.05 * np.sin(0.2 * k)
        kp[:, 1] = 0.05 * np.cos(0.2 * k)
        kp[:, 2] = 0.3
        kp[:, 3:9] = ROT0
        kp[:, 9] = 0.5 + 0.4 * np.sin(0.1 * k)
        trajs[q.request_id] = Trajectory.from_keypoints(t, kp, kind="cubic")
        return None

    done = 0
    while done < 10 * 50:
        res = ex.tick()
        if res.request is not None:
            q = res.request
            make(q)
            assert ex.submit_chunk(q.request_id, q.obs_step, None, trajs[q.request_id], np.zeros(3), {}) == "queued"
        done += res.advanced
    lg = ex.executed_log()
    sel = lg["tau"] >= 5.0
    err = []
    for tau, cmd, ch in zip(lg["tau"][sel], lg["cmd"][sel], lg["chunk"][sel]):
        want = trajs[int(ch)].evaluate(tau)
        err.append(np.abs(cmd[0:3] - want[0:3]).max())
        assert abs(cmd[9] - want[9]) < 1e-9
    # slow smooth motion: the limiter is inactive except for small splice transients
    assert np.median(err) < 1e-7 and max(err) < 2e-3
    assert all(b.refined for b in ex.boundaries)


def test_jump_is_followed_smoothly_without_overshoot():
    ex, robot = stepped(0)
    far = np.array([0.75, 0.4, 0.55])

    def make(q):
        a = line_chunk(q.obs_step, far, [0, 0, 0])
        return a

    drive_stepped(ex, 10 * 40, make)
    cmds = np.array(robot.commands)
    check_limits(cmds, START, ex.cfg)
    np.testing.assert_allclose(cmds[-1, 0:3], far, atol=1e-9)
    # monotone approach on every axis (no overshoot)
    for ax in range(3):
        s = np.sign(far[ax] - START[ax])
        assert np.all(np.diff(cmds[:, ax]) * s >= -1e-12)
        assert np.all((far[ax] - cmds[:, ax]) * s >= -1e-12)
    assert ex.counters["clamps"] > 0


def test_plan_through_a_workspace_face_brakes_inside():
    """A plan running at 0.5 m/s out through the x face: the command brakes and stops on it
    (at the face_margin inside it)."""
    ex, robot = stepped(0)
    drive_stepped(
        ex, 10 * 40, lambda q: line_chunk(q.obs_step, START + np.array([0.05, 0, 0]) * q.obs_step, [0.05, 0, 0])
    )
    cmds = np.array(robot.commands)
    check_limits(cmds, START, ex.cfg)
    assert cmds[-1, 0] == pytest.approx(HI[0] - ex.cfg.face_margin, abs=1e-9)
    vx = np.diff(cmds[:, 0]) / 0.01
    assert vx.max() > 0.45  # it did run at the plan's speed before braking
    assert ex.counters["clamps"] > 0


def test_rot6d_is_orthonormalized_and_degenerate_held():
    ex, robot = stepped(0, max_tilt=None)  # the tracker starts pointing up: no tilt cone here
    res = ex.tick()
    q = res.request
    a = line_chunk(0, START, [0, 0, 0])
    a[:, 3:9] = np.array([2.0, 0.1, 0.0, 0.3, 3.0, 0.0])  # scaled, not orthogonal
    ex.submit_chunk(q.request_id, 0, a, None, np.zeros(3), {})
    for _ in range(20):
        ex.tick()
    c = robot.commands[-1]
    R = rot6d_to_matrix(np.array([2.0, 0.1, 0.0, 0.3, 3.0, 0.0]))
    np.testing.assert_allclose(c[3:6], R[:, 0], atol=1e-12)
    np.testing.assert_allclose(c[6:9], R[:, 1], atol=1e-12)
    held = c[3:9].copy()
    # a degenerate rotation (parallel columns) is not a rotation: the previous one is held
    while True:
        res = ex.tick()
        if res.request is not None:
            b = line_chunk(res.request.obs_step, START, [0, 0, 0])
            b[:, 3:9] = np.array([1.0, 0, 0, 2.0, 0, 0])
            ex.submit_chunk(res.request.request_id, res.request.obs_step, b, None, np.zeros(3), {})
            break
    for _ in range(40):
        ex.tick()
    lg = ex.executed_log()
    assert np.any(lg["flags"] & FLAG_ROT_FALLBACK)
    np.testing.assert_allclose(robot.commands[-1][3:9], held, atol=1e-12)


# =========================================================================== limits under bad chunks


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(0, 4),
    kinds=st.lists(
        st.sampled_from(["random", "nan", "huge", "jump", "traj", "wild_traj", "ok"]), min_size=3, max_size=8
    ),
)
def test_limits_hold_for_any_chunk(seed, d, kinds):
    rng = np.random.default_rng(seed)
    ex, robot = stepped(d)
    i = 0
    done = 0
    while done < 10 * 8 * len(kinds):
        res = ex.tick()
        if res.request is not None:
            q = res.request
            kind = kinds[i % len(kinds)]
            i += 1
            t = q.obs_step
            traj = None
            if kind == "random":
                a = rng.uniform(-3, 3, size=(16, 10))
            elif kind == "nan":
                a = rng.uniform(-1, 1, size=(16, 10))
                a[rng.integers(16), rng.integers(10)] = rng.choice([np.nan, np.inf, -np.inf])
            elif kind == "huge":
                a = rng.uniform(-1, 1, size=(16, 10)) * rng.choice([9.9, 1e3, 1e300])
            elif kind == "jump":
                a = line_chunk(t, rng.uniform(LO - 0.3, HI + 0.3), rng.uniform(-0.2, 0.2, 3))
            elif kind in ("traj", "wild_traj"):
                scale = 0.05 if kind == "traj" else 2.0
                kp = np.tile(np.r_[START, ROT0, 0.5], (16, 1)) + rng.normal(0, scale, (16, 10))
                traj = Trajectory.from_keypoints(t, kp, kind="cubic")
                a = None
            else:
                a = line_chunk(t, START, [0.01, -0.01, 0.0])
            ex.submit_chunk(q.request_id, t, a, traj, rng.uniform(-1, 1, 3), {})
        done += res.advanced
        # every answer (even an invalid one) releases the stepped hold; d = 0 waits one call
        assert res.advanced or res.request is not None
    cmds = np.array(robot.commands)
    check_limits(cmds, START, ex.cfg)
    if "nan" in kinds and i > kinds.index("nan"):
        assert ex.counters["rejected_invalid"] >= 1


def test_huge_and_nan_chunks_rejected_and_counted():
    ex, robot = stepped(0)
    res = ex.tick()
    q = res.request
    bad = line_chunk(0, START, [0, 0, 0])
    bad[3, 1] = np.nan
    assert ex.submit_chunk(q.request_id, 0, bad, None, np.zeros(3), {}) == "invalid"
    assert ex.counters["rejected_invalid"] == 1
    # the invalid answer released the hold; a fresh request follows on the next step start
    q2 = next_request(ex)
    assert q2.request_id == q.request_id + 1 and q2.obs_step == 1
    assert ex.submit_chunk(q2.request_id, q2.obs_step, bad * 0 + 1e4, None, np.zeros(3), {}) == "invalid"
    assert ex.counters["rejected_invalid"] == 2


# =========================================================================== stale, invalid, starvation


def test_stale_chunk_rejected_and_counted():
    ex, robot, mt = manual_realtime(usable_len=3)
    # request 1 is answered after 0.45 s (δ = 5 > usable_len = 3), every other after 0.05 s
    drive_manual(
        ex, 10 * 40, lambda q: 0.45 if q.request_id == 1 else 0.05, lambda q: tagged_chunk(q.obs_step, q.request_id)
    )
    bs = {b.request_id: b for b in ex.boundaries}
    assert bs[1].delta == 5 and not bs[1].accepted
    assert ex.counters["chunks_stale"] == 1
    # the stale chunk was never committed anywhere
    lg = ex.executed_log()
    assert 1 not in set(lg["chunk"].tolist())
    assert all(b.accepted for rid, b in bs.items() if rid != 1)
    assert ex.state().delta_hist[-1] == 1  # the over-usable bin


def next_request(ex: Executor):
    for _ in range(200):
        res = ex.tick()
        if res.request is not None:
            return res.request
    raise AssertionError("no request made")


def test_unknown_duplicate_old_and_malformed_chunks_never_raise():
    ex, robot = stepped(2)
    q = ex.tick().request
    good = tagged_chunk(0, 0)
    assert ex.submit_chunk(999, 0, good, None, np.zeros(3), {}) == "unknown"
    assert ex.submit_chunk("x", 0, good, None, np.zeros(3), {}) == "invalid"
    assert ex.submit_chunk(q.request_id, 0, good[:, :9], None, np.zeros(3), {}) == "invalid"
    q = next_request(ex)  # a new request after the invalid answer
    assert ex.submit_chunk(q.request_id, q.obs_step + 1, good, None, np.zeros(3), {}) == "invalid"  # wrong step
    q = next_request(ex)
    assert ex.submit_chunk(q.request_id, q.obs_step, good, None, np.zeros(2), {}) == "invalid"  # bad goal
    q = next_request(ex)
    assert ex.submit_chunk(q.request_id, q.obs_step, None, None, np.zeros(3), {}) == "invalid"
    q = next_request(ex)
    tr3 = Trajectory.from_keypoints(q.obs_step, np.zeros((16, 3)))
    assert ex.submit_chunk(q.request_id, q.obs_step, None, tr3, np.zeros(3), {}) == "invalid"  # 3-D traj
    q = next_request(ex)
    big = Trajectory.from_keypoints(q.obs_step, np.full((16, 10), 50.0))
    assert ex.submit_chunk(q.request_id, q.obs_step, None, big, np.zeros(3), {}) == "invalid"  # |x| > 10
    q = next_request(ex)
    assert (
        ex.submit_chunk(q.request_id, q.obs_step, tagged_chunk(q.obs_step, 0), None, np.zeros(3), "not a dict")
        == "queued"
    )
    assert ex.submit_chunk(q.request_id, q.obs_step, tagged_chunk(q.obs_step, 0), None, np.zeros(3), {}) == "duplicate"
    c = ex.counters
    assert c["rejected_unknown"] == 1 and c["rejected_duplicate"] == 1 and c["rejected_invalid"] == 7
    old_id = q.request_id
    ex.start_episode(1)
    assert ex.submit_chunk(old_id, q.obs_step, tagged_chunk(q.obs_step, 0), None, np.zeros(3), {}) == "old"
    assert ex.counters["rejected_old"] == 1
    q = ex.tick().request
    assert q.episode == 1 and q.request_id == old_id + 1 and q.obs_step == 0


def test_missing_chunk_gives_smooth_hold_and_one_starvation_event_per_gap():
    ex, robot, mt = manual_realtime()
    policy = {"answer": {0}, "budget": 0}

    def latency(q):
        if policy["budget"] > 0:
            policy["budget"] -= 1
            policy["answer"].add(q.request_id)
        return 0.05 if q.request_id in policy["answer"] else None

    # the first chunk moves at 0.2 m/s; no later request is answered
    drive_manual(ex, 10 * 40, latency, lambda q: line_chunk(q.obs_step, START - np.array([0.15, 0, 0]), [0.02, 0, 0]))
    cmds = np.array(robot.commands)
    check_limits(cmds, START, ex.cfg)
    lg = ex.executed_log()
    starving = (lg["flags"] & FLAG_STARVING) != 0
    assert starving.any()
    first = int(np.argmax(starving))
    assert lg["tau"][first] > 15.0  # the gap starts where the committed plan ends
    h = 0.01
    vel = np.diff(cmds[:, 0]) / h  # vel[i] = velocity of command i + 1
    assert vel[first - 2] == pytest.approx(0.2, abs=1e-6)
    ramp = vel[first - 1 :]
    assert np.all(np.diff(ramp) <= 1e-9) and np.all(np.abs(np.diff(np.r_[vel[first - 2], ramp])) <= 3.0 * h + 1e-9)
    assert abs(ramp[-1]) < 1e-12
    assert np.all(starving[first:])
    assert ex.counters["starvation_events"] == 1
    assert ex.counters["requests_lost"] >= 1  # unanswered requests time out at their deadline
    # answering again ends the gap; losing the stream again is the second event
    policy["budget"] = 2
    drive_manual(ex, 10 * 60, latency, lambda q: line_chunk(q.obs_step, START, [0, 0, 0]))
    assert ex.counters["chunks_accepted"] == 3
    assert ex.counters["starvation_events"] == 2
    check_limits(np.array(robot.commands), START, ex.cfg)


def test_initial_wait_is_not_starvation():
    ex, robot, mt = manual_realtime()
    drive_manual(ex, 50, lambda q: None, lambda q: None)
    assert ex.counters["starvation_events"] == 0
    np.testing.assert_allclose(np.array(robot.commands)[:, 0:3], np.tile(START, (50, 1)))


def test_realtime_loop_skips_when_far_behind():
    ex, robot, mt = manual_realtime()
    ex.run(n_ticks=3)
    mt.advance(0.5)  # the loop stalled for 50 ticks
    ex.run(n_ticks=1)
    c = ex.counters
    assert c["skipped_ticks"] >= 45 and ex.next_tick >= 50
    assert c["late_ticks"] == 1  # one stall


def _realtime_line(mt: ManualTime, v: float):
    """A realtime executor on the fake time ``mt`` following one straight line along y at ``v``
    m per step (every chunk lies on it, answered 50 ms after its request) for 130 ticks: (cfg,
    send times, commanded y, flags)."""
    cfg = ExecutorConfig(mode="realtime")
    ex = Executor(
        TrackerRobot(), cfg, clock=RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    )
    ex.start_episode(0)

    def along(q):
        a = line_chunk(q.obs_step, START, [0.0, v, 0.0])
        a[:, 1] = START[1] + v * (q.obs_step + np.arange(len(a)))
        return a

    drive_manual(ex, 130, lambda q: 0.05, along)
    log = ex.executed_log()
    return cfg, log["t"], log["cmd"][:, 1], log["flags"]


def test_realtime_commands_follow_the_plan_in_real_time_whatever_the_jitter():
    """Each tick wakes up to 1 ms late at random (a loaded host): the commands are the plan where
    it is when they leave, so a steady plan gives a steady commanded speed over the real
    intervals, and no acceleration clamp. Sampled at the ticks' nominal times instead, the speed
    over the jittered intervals varies by ~10 % and trips the acceleration bound."""
    from common.exec_types import FLAG_CLAMP_ACC

    rng = np.random.default_rng(4)

    class Jittery(ManualTime):
        def sleep(self, s: float) -> None:
            super().sleep(s + (float(rng.uniform(0.0, 1e-3)) if s > 0 else 0.0))

    v = 0.025  # m per step along y: 0.25 m/s
    cfg, t, y, flags = _realtime_line(Jittery(), v)
    steady = (t > 0.5) & (y < 0.25)  # on the line, before the face brake
    assert steady.sum() > 40
    speed = np.diff(y[steady]) / np.diff(t[steady])
    assert np.all(np.abs(speed - v / cfg.dt) < 1e-6 * v / cfg.dt + 1e-9), (speed.min(), speed.max())
    assert not np.any(flags[steady] & FLAG_CLAMP_ACC)


def test_realtime_commands_sent_later_than_computed_stay_on_the_plan():
    """Every read of the clock finds up to 2 ms gone (computing, preemption), so each command
    leaves later than it was computed and is carried along the plan to its send time. The next
    tick must take the plan from there: anchored at the computing time instead, the carried part
    read as a tracking error every tick, and closing it made the speed vary by ±5 % over the real
    intervals and tripped the acceleration bound on a steady plan."""
    from common.exec_types import FLAG_CLAMP_ACC

    rng = np.random.default_rng(5)

    class Busy(ManualTime):
        def time(self) -> float:
            self.t += float(rng.uniform(0.0, 2e-3))
            return self.t

    v = 0.03  # m per step along y: 0.3 m/s
    cfg, t, y, flags = _realtime_line(Busy(), v)
    steady = (t > t[0] + 0.5) & (y < 0.3)  # caught up with the line, before the face brake
    assert steady.sum() > 30
    speed = np.diff(y[steady]) / np.diff(t[steady])
    assert np.all(np.abs(speed - v / cfg.dt) < 1e-6), (speed.min(), speed.max())
    assert not np.any(flags[steady] & FLAG_CLAMP_ACC)


# =========================================================================== config and state


def test_config_validation_names_the_field():
    for kw, name in [
        ({"T_a": 20}, "T_a"),
        ({"usable_len": 16}, "usable_len"),
        ({"stepped_delay": 16}, "stepped_delay"),
        ({"forced_shift": 13}, "forced_shift"),
        ({"td_initial": 8}, "td_initial"),
        ({"mode": "fast"}, "mode"),
        ({"v_max": 0.0}, "v_max"),
        ({"workspace_hi": (0.1, 0.1, 0.1)}, "workspace_hi"),
        ({"control_hz": 33.0}, "ticks per step"),
        ({"td_percentile": 101.0}, "td_percentile"),
    ]:
        with pytest.raises(ValueError, match=name):
            ExecutorConfig(**kw)
    assert ExecutorConfig().usable == 15
    with pytest.raises(ValueError, match="clock"):
        Executor(TrackerRobot(), ExecutorConfig(mode="stepped"), clock=RealtimeClock())


def test_state_snapshot_and_log_shapes():
    ex, robot = stepped(1)
    drive_stepped(ex, 10 * 20, lambda q: tagged_chunk(q.obs_step, q.request_id))
    s = ex.state()
    assert s.step == 20 and s.episode == 0
    assert s.committed.shape[1] == 10 and 1 <= s.committed.shape[0] <= 16
    assert s.ee_pos.shape == (3,) and s.ee_vel.shape == (3,) and s.ee_acc.shape == (3,)
    assert 0.0 <= s.gripper <= 1.0 and s.t_d == 1 and s.delta_last == 1
    assert set(s.counters) >= {"chunks_accepted", "chunks_stale", "starvation_events", "rejected_invalid", "clamps"}
    lg = ex.executed_log()
    assert lg["cmd"].shape == (200, 10) and lg["ee_pos"].shape == (200, 3)
    assert lg["step"][-1] == 19 and lg["tau"][15] == pytest.approx(1.5)
    np.testing.assert_allclose(lg["t"], np.arange(200) * 0.01)
    assert set(np.unique(lg["chunk"])) <= {-1} | {b.request_id for b in ex.boundaries}


def test_bench_cli_smoke(capsys):
    import json

    from lago.bench.executor import main

    assert main(["--seconds", "0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"rate_hz", "p50_period_err_ms", "p99_period_err_ms", "realtime_factor", "config"}
    assert 80.0 < out["rate_hz"] < 120.0 and out["realtime_factor"] > 0.5
    # robot_sim's executor: the stack's timing and limits, robot_sim's rt_priority
    assert out["config"]["executor"]["control_hz"] == 100.0 and out["config"]["executor"]["rt_priority"] == 10


def test_realtime_requests_carry_the_time_until_their_answer_must_arrive():
    """A realtime request's ``budget_ms`` is the time until its answer must arrive: before the
    committed plan's last step, and early enough that the next answer, asked on arrival and
    T_d steps slow, lands within this one's chunk; before the first commit, the time until its
    answer would be stale; none on the stepped clock."""
    ex, robot, mt = manual_realtime()
    cfg = ex.cfg
    made = []

    def asked(q) -> float:
        # the newest answer that arrived by now committed steps up to its obs_step + T_p - 1
        end = max((b.obs_step for b in ex.boundaries if b.accepted), default=None)
        made.append((q, None if end is None else end + cfg.T_p - 1, ex.t_d))
        return 0.25 + 0.15 * (len(made) % 4)  # 3-6 steps: T_d moves

    def answer(q) -> None:
        ex.submit_chunk(q.request_id, q.obs_step, tagged_chunk(q.obs_step, q.request_id), None, np.zeros(3), {})

    drive_manual(ex, 10 * 60, asked, None, submit=answer)
    assert len(made) >= 6 and made[0][1] is None
    assert made[0][0].budget_ms == pytest.approx(cfg.usable * cfg.dt * 1e3)
    bound_by_next = 0
    for q, end, t_d in made[1:]:
        steps = min(end - q.obs_step, cfg.T_p - 2 - t_d)  # one step beyond T_d for the next cycle
        bound_by_next += steps < end - q.obs_step
        assert q.budget_ms == pytest.approx(steps * cfg.dt * 1e3)
        assert 0 <= q.budget_ms < cfg.T_p * cfg.dt * 1e3
    assert len({t for *_, t in made}) > 1 and bound_by_next > 0  # both deadlines were met here
    ex_st, _ = stepped(d=3)
    log: list = []
    drive_stepped(ex_st, 100, lambda q: tagged_chunk(q.obs_step, q.request_id), log)
    assert log and all(q.budget_ms is None for q, _ in log)


def test_realtime_announced_start_is_the_plan_in_force_at_the_effect_step():
    """A realtime request made at the step where the previous answer takes effect announces the
    plan's state there from that answer, not from the chunk the last command came from: the
    refiner starts the new trajectory at the announced state, and an announcement read from the
    older chunk made the plan jump by centimetres at every splice (each chunk curves its own way)."""
    ex, robot, mt = manual_realtime()
    trajs: dict[int, Trajectory] = {}
    announced: dict[int, tuple[int, np.ndarray]] = {}
    alpha = 0.002  # m per step², a different curve for each chunk

    def answer(q) -> Trajectory:
        t0 = q.effect_step
        pva = np.asarray(q.effect_pva)
        i = np.arange(16)[:, None]
        sign = 1.0 if q.request_id % 2 else -1.0
        kp = np.tile(pva[0], (16, 1))
        kp[:, 0:3] = pva[0, 0:3] + pva[1, 0:3] * i + sign * 0.5 * alpha * i**2 * np.array([0.0, 1.0, 0.0])
        return Trajectory.from_keypoints(t0, kp, kind="cubic")

    def asked(q) -> float:
        assert q.effect_step is not None and q.effect_pva is not None
        announced[q.request_id] = (q.effect_step, np.asarray(q.effect_pva)[0, 0:3].copy())
        return 0.35

    def submit(q) -> None:
        trajs[q.request_id] = answer(q)
        ex.submit_chunk(q.request_id, q.obs_step, None, trajs[q.request_id], np.zeros(3), {})

    drive_manual(ex, 10 * 60, asked, None, submit=submit)
    bs = [b for b in ex.boundaries if b.accepted]
    assert len(bs) >= 8
    checked = 0
    for prev, b in zip(bs, bs[1:]):
        step, pos = announced[b.request_id]
        if b.effect_step != step or not prev.effect_step <= step:
            continue  # late: it took effect on arrival instead
        checked += 1
        # (the episode's first answer was shifted by its lateness: held)
        np.testing.assert_allclose(pos, trajs[prev.request_id].evaluate(float(step - prev.held))[0:3], atol=1e-9)
    assert checked >= 5


@pytest.mark.parametrize("waits", [True, False])
def test_realtime_first_answer_takes_effect_as_if_on_time(waits):
    """Until the episode's first answer the robot holds still, so that answer's observation is
    current however late it comes: it is shifted later by its lateness past the announced step
    (``held``) instead of losing that many actions, and covers as many steps as an answer on
    time. With ``first_answer_waits=False`` it drops them like any late answer."""
    ex, robot, mt = manual_realtime(first_answer_waits=waits)
    R = ex.cfg.ticks_per_step
    asked: list = []

    def latency(q):
        asked.append(q)
        return 0.95 if len(asked) == 1 else None  # the first answer is ~9 steps late; no other comes

    drive_manual(ex, 11 * R, latency, lambda q: tagged_chunk(q.obs_step, q.request_id))
    b = ex.boundaries[0]
    q = asked[0]
    assert b.request_id == q.request_id and b.accepted
    late = b.effect_step - q.effect_step
    assert late >= 8
    if waits:
        assert b.held == late and b.obs_step == q.obs_step + late
        assert b.delta == q.effect_step - q.obs_step  # the actions an answer on time drops
        # the action the request announced for its effect step drives the step it took effect at
        x = ex.plan_value(float(b.effect_step))[0]
        assert x == pytest.approx(0.3 + 0.001 * q.effect_step)
        # and the plan covers the rest of the chunk from there
        assert ex.plan_value(float(q.obs_step + late + ex.cfg.T_p - 1)) is not None
    else:
        assert b.held == 0 and b.obs_step == q.obs_step and b.delta == b.effect_step - q.obs_step
        assert ex.plan_value(float(b.effect_step))[0] == pytest.approx(0.3 + 0.001 * b.effect_step)
    # a later answer is never shifted
    ex2, _, _ = manual_realtime(first_answer_waits=waits)
    n = [0]

    def lat2(q):
        n[0] += 1
        return 0.95 if n[0] == 1 else 0.45

    drive_manual(ex2, 60 * R, lat2, lambda q: tagged_chunk(q.obs_step, q.request_id))
    later = ex2.boundaries[1:]
    assert later and all(r.held == 0 for r in later)
