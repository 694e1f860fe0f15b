"""The executor's limits hold in wall-clock time on the realtime clock, whatever stalls.

A fake monotonic clock (``ManualTime``) drives the realtime loop; the driver below stalls it
inside ``read_state``, ``command`` and ``advance`` and between ticks, and records the time at
which each command reached it. Over the real time between consecutive commands:
|Δp| <= v_max·Δt and |Δv| <= a_max·Δt per axis (v = Δp/Δt), inside the workspace box. After a
stall the loop runs the tick due now instead of replaying the missed ones, and no two commands
are less than half a control period apart (no catch-up burst).
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.clock import ManualTime, RealtimeClock
from common.execution import FLAG_LATE, Executor, ExecutorConfig
from tests.test_execution import START, TrackerRobot, check_limits, line_chunk

H = 0.01


class StallingRobot(TrackerRobot):
    """A perfect tracker whose calls take time on a fake clock, per a schedule of stalls."""

    def __init__(self, mt: ManualTime, stalls: dict[str, dict[int, float]]):
        super().__init__()
        self.mt = mt
        self.stalls = stalls  # call -> {call index: seconds}
        self.calls = {"read_state": 0, "command": 0, "advance": 0}
        self.times: list[float] = []  # when each command arrived
        self.read_stall: list[float] = []  # stall of each read_state

    def _stall(self, call: str) -> float:
        i = self.calls[call]
        self.calls[call] += 1
        s = self.stalls.get(call, {}).get(i, 0.0)
        self.mt.advance(s)
        return s

    def read_state(self):
        self.read_stall.append(self._stall("read_state"))
        return super().read_state()

    def command(self, action):
        self.times.append(self.mt.time())
        self._stall("command")
        super().command(action)

    def advance(self):
        self._stall("advance")
        super().advance()


def fast_chunk(q, rng):
    """A chunk that moves faster than v_max (so the limits bind), sometimes with a jump."""
    a = line_chunk(q.obs_step, START + rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.12, 0.12, 3))
    if rng.random() < 0.3:
        a[8:, 0:3] += rng.uniform(-0.2, 0.2, 3)
    return a


def run_with_stalls(seed: int, p_stall: float, max_stall: float, n_ticks: int = 600):
    rng = np.random.default_rng(seed)
    mt = ManualTime()
    stalls: dict[str, dict[int, float]] = {"read_state": {}, "command": {}, "advance": {}, "loop": {}}
    for call in stalls:
        for i in range(n_ticks):
            if rng.random() < p_stall:
                # short jitters and long stalls, both
                stalls[call][i] = float(rng.uniform(0, max_stall if rng.random() < 0.5 else 0.012))
    # the watchdog only counts here: slow calls are what this test is about (faults: test_faults.py)
    cfg = ExecutorConfig(mode="realtime", watchdog_policy="degrade")
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    robot = StallingRobot(mt, stalls)
    ex = Executor(robot, cfg, clock=clock)
    ex.start_episode(0)
    t_start = mt.time()
    due: list[tuple[float, object]] = []
    for i in range(n_ticks):
        mt.advance(stalls["loop"].get(i, 0.0))  # the loop itself is descheduled
        for item in [d for d in due if d[0] <= mt.time()]:
            due.remove(item)
            q = item[1]
            ex.submit_chunk(q.request_id, q.obs_step, fast_chunk(q, rng), None, np.zeros(3), {})
        ex.run(n_ticks=1)
        for q in ex.pop_requests():
            due.append((mt.time() + float(rng.uniform(0.01, 0.4)), q))
    return ex, robot, t_start


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), p_stall=st.floats(0.0, 0.2), max_stall=st.floats(0.0, 0.3))
def test_limits_hold_in_wall_time_under_stalls(seed, p_stall, max_stall):
    ex, robot, t_start = run_with_stalls(seed, p_stall, max_stall)
    cmds = np.array(robot.commands)
    times = np.array(robot.times)
    assert len(cmds) == 600 and ex.fault is None
    # the bounds over the time the driver saw between commands
    check_limits(cmds, START, ex.cfg, times=times, t_start=t_start)
    # no burst: consecutive commands at least half a period apart
    assert np.min(np.diff(times)) >= 0.5 * H - 1e-9
    # no replay: each tick ran no earlier than it was due, and within a period of it once the
    # tick's own read_state stall is counted (the loop resynchronised to the tick due now)
    log = ex.executed_log()
    n = np.round(log["tau"] * ex.cfg.ticks_per_step).astype(int)
    lateness = (times - t_start) - n * H
    assert np.all(lateness >= -1e-9)
    assert np.all(lateness < H + np.array(robot.read_stall[1:]) + 1e-9)  # [0]: start_episode's read
    # the tick indices only grow, and a stall shows in the counters and the flags
    assert np.all(np.diff(n) >= 1)
    skipped = int(n[-1] + 1 - len(n))  # tick indices never run
    assert ex.counters["skipped_ticks"] == skipped
    if skipped:
        assert np.any(log["flags"] & FLAG_LATE)


def test_a_stall_is_followed_without_a_catch_up_burst():
    # the pattern: a 151 ms stall in the middle of a motion at the speed limit
    mt = ManualTime()
    cfg = ExecutorConfig(mode="realtime")
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    robot = StallingRobot(mt, {"read_state": {100: 0.151}})
    ex = Executor(robot, cfg, clock=clock)
    ex.start_episode(0)
    t_start = mt.time()
    q = ex.tick().request
    ex.submit_chunk(q.request_id, q.obs_step, line_chunk(0, START, [0.06, 0, 0]), None, np.zeros(3), {})
    for _ in range(130):
        ex.run(n_ticks=1)
        for r in ex.pop_requests():
            ex.submit_chunk(
                r.request_id,
                r.obs_step,
                line_chunk(r.obs_step, START + [0.06 * r.obs_step, 0, 0], [0.06, 0, 0]),
                None,
                np.zeros(3),
                {},
            )
    times = np.array(robot.times) - t_start
    x = np.array(robot.commands)[:, 0]
    check_limits(np.array(robot.commands), START, cfg, times=times)
    # commands within any 20 ms window: at most 4 (one per half period), never a replay of 15
    for t in times:
        assert np.sum((times >= t) & (times < t + 0.02)) <= 4
    # wall-clock speed over 20 ms windows stays within v_max
    for i in range(len(times)):
        j = np.searchsorted(times, times[i] + 0.02)
        if j < len(times):
            assert abs(x[j] - x[i]) / (times[j] - times[i]) <= cfg.v_max * (1 + 1e-9)
    assert ex.counters["skipped_ticks"] >= 14 and ex.counters["late_ticks"] >= 1
