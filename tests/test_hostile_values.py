"""Well-formed messages with hostile values: each crash, freeze and steering case of the review is
a regression test here (no Zenoh needed; the full-stack run is ``tests/reliability``).

- Bounds on the wire: ids and steps beyond int32, stamps beyond int64, a trajectory starting at
  step 1e300, a start state of 1e3, a workspace of ±1000 m are refused by the decoder.
- The order filters cannot be poisoned: after a forged stamp, episode or request id, the real
  stream is accepted at its next message (or, for a forged first message, within ``resync_s``).
- The executor refuses a trajectory far outside its chunk's steps, and stops and latches when
  the measured end effector stops following its command (whatever the chunks say).
"""

from __future__ import annotations

import numpy as np
import pytest

from common import messages as M
from common.clock import ManualTime, RealtimeClock
from common.codec import DecodeError, decode, encode
from common.execution import FLAG_FAULT, Executor, ExecutorConfig, StreamPosition
from common.robot import RobotState
from common.trajectory import Trajectory
from common.transport import ChunkOrder, StampOrder
from tests.test_execution import START, TrackerRobot, check_limits, line_chunk, manual_realtime

BIG = 2**64 - 1
S = 10**9  # ns per second


# --------------------------------------------------------------------------- the wire


def state(step=0, stamp=0, episode=0, last_request_id=-1):
    return M.ExecState(
        episode=episode,
        step=step,
        ee_pos=np.zeros(3),
        ee_vel=np.zeros(3),
        ee_acc=np.zeros(3),
        gripper=0.5,
        committed_start_step=step,
        committed=np.zeros((0, 10), np.float32),
        active_chunk=-1,
        delta_last=-1,
        t_d=1,
        stamp_ns=stamp,
        last_request_id=last_request_id,
    )


def chunk(rid=0, obs=0, stamp=0, episode=0, **kw):
    return M.PolicyChunk(
        request_id=rid,
        episode=episode,
        obs_step=obs,
        actions=np.zeros((16, 10), np.float32),
        goal=np.zeros(3, np.float32),
        variant="x",
        model_id="m",
        inference_ms=0.0,
        stamp_ns=stamp,
        **kw,
    )


def _wire(msg: M.Message, edit=None, **fields) -> bytes:
    """``msg`` encoded, then fields overwritten with raw values (bypassing validation), as a
    hostile sender would; ``edit(obj)`` may change the decoded map in place."""
    import msgpack

    from common.codec import _ext_array, _ext_hook

    obj = msgpack.unpackb(encode(msg), raw=False, ext_hook=_ext_hook)
    obj.update(fields)
    if edit is not None:
        edit(obj)
    return msgpack.packb(obj, default=lambda o: _ext_array(o) if isinstance(o, np.ndarray) else None, use_bin_type=True)


@pytest.mark.parametrize("field", ["episode", "request_id", "obs_step"])
@pytest.mark.parametrize("value", [BIG, 2**31, -1])
def test_ids_and_steps_beyond_int32_are_refused(field, value):
    with pytest.raises(DecodeError) as e:
        decode(_wire(chunk(), **{field: value}), M.PolicyChunk)
    assert e.value.field.split(".")[0] == field


@pytest.mark.parametrize("field", ["stamp_ns", "seq"])
def test_stamps_beyond_int64_are_refused(field):
    with pytest.raises(DecodeError):
        decode(_wire(chunk(), **{field: BIG}), M.PolicyChunk)


def test_a_trajectory_at_step_1e300_is_refused():
    tr = M.TrajectoryMsg(t0=0.0, durations=np.ones(1), coeffs=np.zeros((1, 10, 6)))
    ex = M.ExecChunk(
        **chunk().model_dump(exclude={"schema_version", "robot_id", "seq", "stamp_ns"}),
        source="policy",
        trigger="t",
        plan_ms=0.0,
        trajectory=tr,
        samples=np.zeros((16, 10), np.float32),
        refine_ms=0.0,
    )
    bad = _wire(ex, edit=lambda o: o["trajectory"].update(t0=1e300))
    with pytest.raises(DecodeError) as e:
        decode(bad, M.ExecChunk)
    assert e.value.field.startswith("trajectory")


def test_start_state_and_workspace_far_outside_are_refused():
    with pytest.raises(ValueError):
        chunk(effect_step=3, effect_pva=np.full((3, 10), 1e3))
    with pytest.raises(ValueError):
        M.Scene(scene_id=0, workspace_lo=np.full(3, -1000.0), workspace_hi=np.full(3, 1000.0))
    with pytest.raises(ValueError, match="exceed"):
        M.Scene(scene_id=0, workspace_lo=np.ones(3), workspace_hi=np.zeros(3))
    chunk(effect_step=3, effect_pva=np.full((3, 10), 9.0))  # within the bound: fine


# --------------------------------------------------------------------------- order filters


class Clock:
    def __init__(self):
        self.t = 10 * S

    def __call__(self) -> int:
        return self.t


def test_a_forged_far_future_stamp_does_not_freeze_the_stream():
    clk = Clock()
    f = StampOrder(clock=clk)
    assert f(state(1, stamp=5 * S))
    refusal = f(state(2, stamp=2**63 - 1))
    assert not refusal and refusal.reason == "stamp_ahead"
    clk.t += S // 10
    assert f(state(2, stamp=5 * S + S // 10))  # the real stream's next message
    # a stamp ahead by less than the elapsed time plus the jitter allowance passes (a late sender)
    clk.t += S // 10
    assert f(state(3, stamp=5 * S + S // 10 + S // 10 + S // 2))


def test_a_forged_episode_jump_is_refused():
    clk = Clock()
    f = StampOrder(clock=clk)
    assert f(state(1, stamp=S, episode=3))
    clk.t += 1000
    assert f(state(0, stamp=S + 10, episode=4))  # the next episode
    clk.t += 1000
    r = f(state(0, stamp=S + 20, episode=2**31 - 1))
    assert not r and r.reason == "episode_ahead"
    clk.t += 1000
    assert f(state(0, stamp=S + 30, episode=0))  # a new executor process: episodes begin again


def test_a_forged_first_message_is_left_behind_within_the_resync_time():
    clk = Clock()
    f = StampOrder(clock=clk)
    assert f(state(0, stamp=2**62))  # nothing to compare the first message with
    real, accepted_at = 7 * S, None
    for k in range(20):  # the real stream at 10 Hz
        clk.t += S // 10
        real += S // 10
        if f(state(k, stamp=real)):
            accepted_at = k
            break
    assert accepted_at is not None and (accepted_at + 1) * 0.1 <= 0.5 + 0.1 + 1e-9
    assert f.resyncs == 1 and f.newest.stamp_ns == real
    clk.t += S // 10
    assert f(state(99, stamp=real + S // 10))  # and the stream goes on


def test_replays_of_old_messages_never_resync():
    clk = Clock()
    f = StampOrder(clock=clk)
    rng = np.random.default_rng(0)
    stamps = [S + k * (S // 10) for k in range(30)]
    for k, s in enumerate(stamps):  # the real stream, 3 s of it
        clk.t += S // 10
        assert f(state(k, stamp=s))
    for _ in range(400):  # then the publisher goes quiet and old messages are replayed for 4 s
        clk.t += S // 100
        assert not f(state(0, stamp=stamps[int(rng.integers(len(stamps)))]))
    assert f.resyncs == 0 and f.newest.stamp_ns == stamps[-1]


def test_chunk_order_refuses_answers_to_nothing_asked_and_recovers():
    st = {"s": state(step=10, stamp=100, episode=2, last_request_id=7)}
    f = ChunkOrder(15, state=lambda: st["s"])
    assert f(chunk(rid=7, obs=9, stamp=1, episode=2))
    for bad, reason in [
        (dict(episode=2**31 - 1), "episode_ahead"),
        (dict(rid=2**31 - 1), "id_ahead"),
        (dict(obs=2**31 - 1), "step_ahead"),
    ]:
        kw = dict(rid=7, obs=9, stamp=2, episode=2) | bad
        r = f(chunk(**kw))
        assert not r and r.reason == reason
    # a forged chunk within the slack (the next episode, or an id the state has not shown yet)
    # gets in, but once a newer state still does not confirm it, the real stream is accepted
    assert f(chunk(rid=9, obs=9, stamp=3, episode=3))
    assert not f(chunk(rid=8, obs=10, stamp=4, episode=2))  # same state: it could be a race
    st["s"] = state(step=11, stamp=200, episode=2, last_request_id=8)
    assert f(chunk(rid=8, obs=10, stamp=4, episode=2)) and f.resyncs == 1
    assert not f(chunk(rid=8, obs=10, stamp=4, episode=2))  # duplicates are still refused
    assert not f(chunk(rid=7, obs=9, stamp=5, episode=2))  # and older answers


def test_chunk_order_forgets_a_forged_next_episode_when_answers_beat_the_state():
    # states come once a tick and show a request only from the tick after it was issued, so a
    # fast pipeline's answer arrives while the receiver's state still shows the request before
    st = {"s": state(step=20, stamp=100, episode=2, last_request_id=6)}
    f = ChunkOrder(15, state=lambda: st["s"])
    assert f(chunk(rid=7, obs=20, stamp=1, episode=3))  # forged: the next episode, the live id
    accepted = []
    for k in range(1, 6):  # request 7 + k issued at step 20 + 5k, answered before the next state
        st["s"] = state(step=20 + 5 * k, stamp=100 + k, episode=2, last_request_id=6 + k)
        if f(chunk(rid=7 + k, obs=20 + 5 * k, stamp=1 + k, episode=2)):
            accepted.append(k)
    assert accepted and accepted[0] == 1 and f.resyncs == 1, accepted
    assert accepted == [1, 2, 3, 4, 5]


def test_executor_stream_position_bars_ids_not_issued():
    ex = Executor(TrackerRobot(), ExecutorConfig(mode="stepped"))
    ex.start_episode(4)
    f = ChunkOrder(None, state=ex.stream_position, id_lead=0)
    pos = ex.stream_position()
    assert isinstance(pos, StreamPosition) and pos.episode == 4 and pos.last_request_id == -1
    rid = ex.tick().request.request_id  # the first request
    assert not f(chunk(rid=rid + 1, obs=0, stamp=1, episode=4))
    assert f(chunk(rid=rid, obs=0, stamp=1, episode=4))
    # no lateness check in front of the executor: it measures δ of late chunks itself
    ex2 = ChunkOrder(None, state=lambda: StreamPosition(4, 500, rid, 1))
    assert ex2(chunk(rid=rid, obs=0, stamp=1, episode=4))


# --------------------------------------------------------------------------- the executor


def _next_request(ex: Executor, ticks: int = 50):
    for _ in range(ticks):
        res = ex.tick()
        if res.request is not None:
            return res.request
    raise AssertionError(f"no request in {ticks} ticks")


def test_executor_refuses_a_trajectory_far_from_its_chunk_and_keeps_running():
    ex = Executor(TrackerRobot(), ExecutorConfig(mode="stepped"))
    ex.start_episode(0)
    q = ex.tick().request
    far = Trajectory(t0=1e9, durations=np.ones(1), coeffs=np.zeros((1, 10, 2)))
    assert ex.submit_chunk(q.request_id, q.obs_step, None, far, np.zeros(3)) == "invalid"
    assert ex.counters["rejected_horizon"] == 1
    q = _next_request(ex)  # the refused request is asked again
    long = Trajectory(t0=float(q.obs_step), durations=np.full(1, 1e5), coeffs=np.zeros((1, 10, 2)))
    assert ex.submit_chunk(q.request_id, q.obs_step, None, long, np.zeros(3)) == "invalid"
    assert ex.counters["rejected_horizon"] == 2
    q = _next_request(ex)
    good = line_chunk(q.obs_step, START, [0.01, 0, 0])
    assert ex.submit_chunk(q.request_id, q.obs_step, good, None, np.zeros(3)) == "queued"
    advanced = 0
    for _ in range(40):
        res = ex.tick()
        advanced += res.advanced
        if res.request is not None:
            r = res.request
            ex.submit_chunk(r.request_id, r.obs_step, line_chunk(r.obs_step, START, [0.0, 0, 0]), None, np.zeros(3))
    assert advanced >= 30 and ex.counters["chunks_accepted"] >= 1 and ex.fault is None


class StuckRobot(TrackerRobot):
    """Follows its commands until ``stuck_at`` ticks, then stays where it is (a collision, a lost
    servo, or a command it cannot follow); ``lag`` adds a constant tracking offset."""

    def __init__(self, stuck_at: int | None = None, lag: float = 0.0, spike: tuple[int, int, float] | None = None):
        super().__init__()
        self.stuck_at, self.lag, self.spike = stuck_at, lag, spike

    def read_state(self) -> RobotState:
        p = self.p.copy()
        p[0] += self.lag
        if self.spike is not None and self.spike[0] <= self.ticks < self.spike[1]:
            p[2] += self.spike[2]
        return RobotState(p, self.r.copy(), self.v.copy(), self.g)

    def advance(self) -> None:
        if self.stuck_at is not None and self.ticks >= self.stuck_at:
            self.v = np.zeros(3)
            self.ticks += 1
            return
        super().advance()


def _drive(robot, n=400, v=0.03):
    mt = ManualTime()
    cfg = ExecutorConfig(mode="realtime")
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    ex = Executor(robot, cfg, clock=clock)
    ex.start_episode(0)
    times = []
    orig = robot.command

    def command(a):
        times.append(mt.time())
        orig(a)

    robot.command = command
    t_start = mt.time()
    for _ in range(n):
        if ex.stopped:
            break
        ex.run(n_ticks=1)
        for q in ex.pop_requests():  # a line along y at 0.3 m/s (1.5 s to the workspace face)
            ex.submit_chunk(
                q.request_id,
                q.obs_step,
                line_chunk(q.obs_step, START + [0, v * q.obs_step, 0], [0, v, 0]),
                None,
                np.zeros(3),
                {},
            )
    return ex, np.array(robot.commands), np.array(times), t_start


def test_a_robot_that_stops_following_is_braked_and_latched():
    robot = StuckRobot(stuck_at=60)
    ex, cmds, times, t0 = _drive(robot)
    f = ex.fault
    assert f is not None and f.kind == "following_error" and f.call == "following"
    assert "following error" in f.reason and ex.counters["following_error_stops"] == 1
    # it fired once the error had been over the bound for following_error_s, not before
    # (tick n compares the measurement with command n - 1; the robot stands still from tick 60)
    err = np.linalg.norm(cmds[:-1, 0:3] - robot.p, axis=1)
    ticks = np.arange(1, len(cmds))
    first_over = int(ticks[np.argmax((ticks > 60) & (err > ex.cfg.following_error_m))])
    log = ex.executed_log()
    stop = (log["flags"] & FLAG_FAULT) != 0
    k = int(np.argmax(stop))
    assert 0 < (k - first_over) * 0.01 <= ex.cfg.following_error_s + 0.02
    # the stop brakes the command stream within the limits, and then holds
    check_limits(cmds, START, ex.cfg, times=times, t_start=t0)
    assert np.all(np.diff(cmds[k - 1 :, 1]) >= -1e-12) and np.allclose(cmds[-1], cmds[-2])
    assert ex.stopped


def test_tracking_lag_under_the_bound_and_short_spikes_do_not_stop():
    ex, *_ = _drive(StuckRobot(lag=0.12))
    assert ex.fault is None
    ex, *_ = _drive(StuckRobot(spike=(100, 108, 0.5)))  # 0.08 s over: a glitch, not a fault
    assert ex.fault is None and ex.counters["chunks_accepted"] > 3


def test_forged_orientation_flips_are_turned_at_the_rate_limit():
    """Chunks whose orientation flips at every step (what a forged stream can send): the commanded
    orientation turns at most w_max over the real time between commands."""
    from common.geometry import matrix_to_rot6d, rot6d_to_matrix

    ex, robot, mt = manual_realtime()
    cfg = ex.cfg
    rng = np.random.default_rng(3)
    flips = [matrix_to_rot6d(np.diag(d)) for d in ([1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1], [1.0, 1, 1])]
    times = []
    orig = robot.command
    robot.command = lambda a: (times.append(mt.time()), orig(a))
    for _ in range(300):
        ex.run(n_ticks=1)
        for q in ex.pop_requests():
            acts = line_chunk(q.obs_step, START, [0, 0, 0])
            acts[:, 3:9] = [flips[int(rng.integers(4))] for _ in range(len(acts))]
            ex.submit_chunk(q.request_id, q.obs_step, acts, None, np.zeros(3), {})
    cmds = np.array(robot.commands)
    R = np.stack([rot6d_to_matrix(c[3:9]) for c in cmds])
    ang = np.arccos(np.clip((np.einsum("nij,nij->n", R[:-1], R[1:]) - 1.0) / 2.0, -1.0, 1.0))
    dt = np.diff(np.array(times))
    assert np.all(ang <= cfg.w_max * dt + 1e-9)
    assert ang.max() > 0.5 * cfg.w_max * 0.01  # it did turn
    assert ex.counters["clamps"] > 0


def test_an_older_answer_arriving_in_the_same_tick_as_a_newer_one_never_replaces_it():
    """An abandoned request's answer and its successor's, both handed in before the next tick,
    the newer first: the newer one drives the robot."""
    ex, robot, _ = manual_realtime()
    ex.run(n_ticks=1)
    q0 = ex.pop_requests()[0]
    ex.abandon_pending()
    q1 = None
    for _ in range(50):
        ex.run(n_ticks=1)
        if rs := ex.pop_requests():
            q1 = rs[0]
            break
    assert q1 is not None and q1.request_id > q0.request_id
    new = line_chunk(q1.obs_step, START + [0, 0.05, 0], [0, 0, 0])
    old = line_chunk(q0.obs_step, START + [0, -0.05, 0], [0, 0, 0])
    assert ex.submit_chunk(q1.request_id, q1.obs_step, new, None, np.zeros(3), {}) == "queued"
    assert ex.submit_chunk(q0.request_id, q0.obs_step, old, None, np.zeros(3), {}) == "queued"
    ex.run(n_ticks=60)
    assert ex.state().active_chunk == q1.request_id
    assert robot.p[1] == pytest.approx(0.05) and ex.counters["rejected_old"] == 1
