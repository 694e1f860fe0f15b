"""Driver faults: the executor stops safely, latches, and reports; the watchdog times every call.

The driver is the perfect tracker of ``test_execution`` with a fault injected at a given call:
an exception in ``read_state``/``command``/``observe``, a non-finite state, or a slow call on
the fake realtime clock. Every run moves at 0.5 m/s when the fault comes, so the stop has to
brake.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.clock import ManualTime, RealtimeClock
from common.execution import FLAG_FAULT, DriverFaultError, Executor, ExecutorConfig
from common.robot import RobotState
from tests.test_execution import START, TrackerRobot, check_limits, line_chunk

V = 0.05  # m per step along x: 0.5 m/s


class FaultyRobot(TrackerRobot):
    """Tracker that fails at the ``at``-th call of ``call`` (and every call after, for "raise")."""

    def __init__(self, mt: ManualTime, call: str, how: str, at: int, slow_s: float = 0.03):
        super().__init__()
        self.mt, self.call, self.how, self.at, self.slow_s = mt, call, how, at, slow_s
        self.n = {"read_state": 0, "command": 0, "observe": 0, "advance": 0}
        self.times: list[float] = []
        self.calls_after: dict[str, int] = {k: 0 for k in self.n}

    def _maybe_fail(self, name: str) -> bool:
        i = self.n[name]
        self.n[name] += 1
        if name != self.call or i < self.at:
            return False
        self.calls_after[name] += 1
        if self.how == "raise":
            raise RuntimeError(f"injected {name} failure")
        if self.how == "slow":
            self.mt.advance(self.slow_s)
            return False
        return self.how == "nan"

    def read_state(self) -> RobotState:
        if self._maybe_fail("read_state"):
            return RobotState(np.array([np.nan, 0.0, 0.3]), self.r.copy(), self.v.copy(), self.g)
        return super().read_state()

    def observe(self):
        self._maybe_fail("observe")
        return super().observe()

    def command(self, action):
        self._maybe_fail("command")
        self.times.append(self.mt.time())
        super().command(action)

    def advance(self):
        self._maybe_fail("advance")
        super().advance()


def make(call: str, how: str, at: int, **cfg_kw):
    mt = ManualTime()
    cfg = ExecutorConfig(mode="realtime", **cfg_kw)
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    robot = FaultyRobot(mt, call, how, at)
    ex = Executor(robot, cfg, clock=clock)
    return ex, robot, mt


def drive(ex: Executor, n_ticks: int) -> int:
    """Run the loop, answering every request at once with a line at 0.5 m/s; returns ticks run."""
    done = 0
    for _ in range(n_ticks):
        if ex.stopped:
            break
        done += ex.run(n_ticks=1)
        for q in ex.pop_requests():
            ex.submit_chunk(
                q.request_id,
                q.obs_step,
                line_chunk(q.obs_step, START + [V * q.obs_step, 0, 0], [V, 0, 0]),
                None,
                np.zeros(3),
                {},
            )
    return done


@pytest.mark.parametrize("call,how", [("read_state", "raise"), ("read_state", "nan"), ("observe", "raise")])
def test_unreadable_driver_brakes_to_rest_within_limits_and_latches(call, how):
    at = 45 if call == "read_state" else 4  # observe runs once a step: its 5th call is tick 40
    ex, robot, mt = make(call, how, at)
    ex.start_episode(0)
    t_start = mt.time()
    drive(ex, 400)
    f = ex.fault
    assert f is not None and f.call == call and call in f.reason
    assert f.kind == ("nonfinite" if how == "nan" else "raised")
    assert ex.stopped
    # the measurement stopped being used at once: read_state/observe were not called again
    assert robot.calls_after[call] == 1
    if call == "read_state":
        assert robot.n["read_state"] == at + 1  # call 0 is start_episode's read, call `at` failed
    log = ex.executed_log()
    stop = (log["flags"] & FLAG_FAULT) != 0
    assert stop.any() and np.all(stop[np.argmax(stop) :])  # every tick after the fault is a stop tick
    cmds = np.array(robot.commands)
    assert len(cmds) == len(log["t"])
    # the robot was moving; the stop braked it within the limits (wall time) and came to rest
    check_limits(cmds, START, ex.cfg, times=np.array(robot.times), t_start=t_start)
    k = int(np.argmax(stop))
    v_before = (cmds[k - 1, 0] - cmds[k - 2, 0]) / 0.01
    assert v_before > 0.3
    assert np.all(np.diff(cmds[k - 1 :, 0]) >= -1e-12)  # no reversal: a stop, not a move
    assert np.allclose(cmds[-1], cmds[-2])  # at rest
    assert ex.state().cmd_vel.tolist() == [0.0, 0.0, 0.0]
    n_brake = int(stop.sum())
    assert n_brake <= int(np.ceil(0.6 / (3.0 * 0.01))) + 2  # a stop from <= v_max at a_max
    # latched: no new episode until cleared, and run() does nothing
    assert ex.run(n_ticks=10) == 0
    with pytest.raises(DriverFaultError, match=call):
        ex.start_episode(1)
    assert ex.clear_fault() is f and ex.fault is None
    robot.call = "none"  # the driver was repaired
    ex.start_episode(1)
    assert drive(ex, 30) == 30 and ex.fault is None


def test_command_exception_stops_commanding_at_once():
    ex, robot, mt = make("command", "raise", 120)
    ex.start_episode(0)
    drive(ex, 300)
    f = ex.fault
    assert f is not None and f.call == "command" and f.kind == "raised"
    assert "command() raised RuntimeError: injected command failure" == f.reason
    assert ex.stopped
    # the driver refused the command: nothing more was sent (its last accepted one is the hold)
    assert robot.calls_after["command"] == 1 and len(robot.commands) == 120
    assert robot.n["advance"] == 120
    with pytest.raises(DriverFaultError):
        ex.start_episode(1)


def test_start_state_not_finite_latches_without_commanding():
    ex, robot, mt = make("read_state", "nan", 0)
    with pytest.raises(DriverFaultError, match="non-finite state at the start"):
        ex.start_episode(0)
    assert ex.stopped and robot.commands == []


@pytest.mark.parametrize("policy", ["abort", "degrade"])
def test_slow_command_is_timed_and_aborts_or_degrades(policy):
    ex, robot, mt = make("command", "slow", 100, watchdog_policy=policy)
    ex.start_episode(0)
    t_start = mt.time()
    drive(ex, 300)
    timing = ex.driver_timing()
    assert timing["command"]["p99_ms"] == pytest.approx(30.0)
    assert timing["read_state"]["p99_ms"] == pytest.approx(0.0)
    assert ex.counters["driver_over_budget"] == timing["command"]["over_budget"] >= 3
    check_limits(np.array(robot.commands), START, ex.cfg, times=np.array(robot.times), t_start=t_start)
    if policy == "abort":
        f = ex.fault
        assert f is not None and f.kind == "over_budget" and f.call == "command"
        assert f.reason.startswith("watchdog: command() took 30.0 ms, over the 5 ms budget, on 3 consecutive")
        # three slow ticks, then only stop ticks (each slow call also made the loop skip ticks)
        flags = ex.executed_log()["flags"]
        assert int(np.sum((flags & FLAG_FAULT) == 0)) == 103 and f.tick > 102
        assert ex.stopped and np.allclose(robot.commands[-1], robot.commands[-2])
    else:
        assert ex.fault is None and ex.counters["driver_over_budget"] >= 100
    samples = ex.pop_driver_samples()
    assert len(samples["command"]) == len(robot.commands) + robot.calls_after["command"] * 0
    assert ex.pop_driver_samples() == {}


def test_watchdog_counts_but_does_not_abort_on_the_stepped_clock():
    mt = ManualTime()
    cfg = ExecutorConfig(mode="stepped")
    from common.clock import SteppedClock

    robot = FaultyRobot(mt, "read_state", "slow", 5)
    ex = Executor(robot, cfg, clock=SteppedClock(cfg.dt, cfg.control_hz, time_fn=mt.time))
    ex.start_episode(0)
    for _ in range(50):
        res = ex.tick()
        if res.request is not None:
            q = res.request
            ex.submit_chunk(q.request_id, q.obs_step, line_chunk(q.obs_step, START, [0, 0, 0]), None, np.zeros(3), {})
    assert ex.fault is None and ex.counters["driver_over_budget"] >= 40


def test_watchdog_config_comes_from_the_stack_file():
    from common.config import load_config

    cfg = load_config(None, env={"LAGO_WATCHDOG__BUDGET_MS": "2.5", "LAGO_WATCHDOG__POLICY": "degrade"})
    ec = ExecutorConfig.from_stack(cfg.timing, cfg.limits, cfg.watchdog)
    assert ec.driver_budget_ms == 2.5 and ec.watchdog_policy == "degrade" and ec.watchdog_abort_after == 3
    with pytest.raises(ValueError, match="watchdog_policy"):
        ExecutorConfig(watchdog_policy="ignore")
