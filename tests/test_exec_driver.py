"""The driver guard alone: call timing against the budget, the abort streak, exceptions, the
following-error check and the latch; the measurement checks."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.clock import ManualTime, RealtimeClock
from common.exec_config import ExecutorConfig
from common.exec_driver import FAILED, DriverGuard, Measured, describe, finite_state
from common.exec_types import COUNTER_NAMES, DriverFault
from common.robot import RobotState


def guard(simulated: bool = True, **kw):
    mt = ManualTime()
    cfg = ExecutorConfig(**kw)
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    clock.start()
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    found: list[tuple[str, str, str]] = []
    g = DriverGuard(cfg, clock, threading.RLock(), counters, simulated, lambda *f: found.append(f))
    return g, mt, counters, found


def slow(mt: ManualTime, s: float, value=None):
    def fn(*args):
        mt.advance(s)
        return value

    return fn


def test_calls_are_timed_and_counted_over_budget():
    g, mt, c, found = guard()  # 5 ms budget
    assert g.call("read_state", slow(mt, 0.002, "ok")) == "ok"
    g.call("command", slow(mt, 0.007), np.zeros(10))
    g.call("observe", slow(mt, 0.050))  # timed, never held to the budget
    g.call("advance", slow(mt, 0.050))  # a simulated driver's advance is the simulation: not budgeted
    assert c["driver_over_budget"] == 1 and not found
    t = g.timing()
    assert t["read_state"]["n"] == 1.0 and np.isclose(t["read_state"]["max_ms"], 2.0)
    assert t["command"]["over_budget"] == 1.0 and t["observe"]["over_budget"] == 0.0
    samples = g.pop_samples()
    assert set(samples) == {"read_state", "command", "observe", "advance"} and g.pop_samples() == {}


def test_advance_is_budgeted_on_hardware():
    g, mt, c, _ = guard(simulated=False)
    g.call("advance", slow(mt, 0.006))
    assert c["driver_over_budget"] == 1


def test_abort_after_consecutive_ticks_over_budget():
    g, mt, c, found = guard(watchdog_abort_after=3)
    for i in range(2):
        g.begin_tick()
        g.call("read_state", slow(mt, 0.006))
        g.end_tick()
    g.begin_tick()  # a tick within budget resets the streak
    g.call("read_state", slow(mt, 0.001))
    g.end_tick()
    for i in range(3):
        g.begin_tick()
        g.call("read_state", slow(mt, 0.004))
        g.call("command", slow(mt, 0.008 + i * 0.001))
        g.end_tick()
    assert len(found) == 1 and found[0][:2] == ("command", "over_budget") and "3 consecutive" in found[0][2]


def test_degrade_and_the_stepped_clock_never_abort():
    for kw in ({"watchdog_policy": "degrade"}, {"mode": "stepped"}):
        g, mt, c, found = guard(**kw)
        for _ in range(5):
            g.begin_tick()
            g.call("read_state", slow(mt, 0.006))
            g.end_tick()
        assert not found and c["driver_over_budget"] == 5


def boom(*args):
    raise RuntimeError("bus off")


def test_an_exception_is_a_fault_and_a_failed_command_ends_the_stop():
    g, mt, c, found = guard()
    assert g.call("read_state", boom) is FAILED
    assert found == [("read_state", "raised", "read_state() raised RuntimeError: bus off")]
    g.latch(DriverFault("read_state", "raised", "x", 0, 5, 0.5), can_brake=True)
    assert g.fault is not None and g.stop_cmds and not g.stopped and c["driver_faults"] == 1
    assert g.call("command", boom, np.zeros(10)) is FAILED
    assert len(found) == 1 and g.stopped and not g.stop_cmds  # latched already: only logged


def test_latch_and_clear():
    g, *_ = guard()
    assert g.clear() is None
    g.latch(DriverFault("command", "raised", "x", 0, 5, 0.5), can_brake=True)
    assert g.stopped and not g.stop_cmds  # the driver takes no commands: nothing to brake
    f = g.clear()
    assert f.call == "command" and g.fault is None and not g.stopped
    g.latch(DriverFault("read_state", "nonfinite", "y", 0, 9, 0.9), can_brake=True)
    with pytest.raises(RuntimeError, match="still running"):
        g.clear()
    g.end_stop()
    assert g.clear().kind == "nonfinite"
    g.latch(DriverFault("reset", "raised", "z", 1, 0, 0.0), can_brake=False)
    assert g.stopped  # no command stream yet


def test_following_error_latches_once_held_for_its_time():
    g, mt, c, found = guard()  # 0.15 m for 0.1 s
    cmd = np.array([0.5, 0.0, 0.3])
    assert not g.following_error(cmd + [0.1, 0, 0], cmd)
    assert not g.following_error(cmd + [0.2, 0, 0], cmd)
    mt.advance(0.05)
    assert not g.following_error(cmd + [0.3, 0, 0], cmd)
    assert not g.following_error(cmd, cmd)  # back within the bound: the time starts again
    assert not g.following_error(cmd + [0.2, 0, 0], cmd)
    mt.advance(0.1)
    assert g.following_error(cmd + [0.2, 0, 0], cmd)
    assert c["following_error_stops"] == 1 and found[0][:2] == ("following", "following_error")
    assert "up to 0.300 m" in found[0][2]


def state(pos=(0.5, 0.0, 0.3), vel=(0.0, 0.0, 0.0), grip=0.5):
    return RobotState(np.array(pos, float), np.array([1.0, 0, 0, 0, 1, 0]), np.array(vel, float), grip)


def test_finite_state_and_describe():
    assert finite_state(state())
    assert not finite_state(state(pos=(np.nan, 0, 0)))
    assert not finite_state(state(grip=np.inf))
    assert not finite_state(RobotState(np.zeros(2), np.zeros(6), np.zeros(3), 0.0))
    assert not finite_state(object())
    assert describe(state(pos=(np.nan, 0, 0))).startswith("ee_pos=[nan, 0.0, 0.0]")


def test_measured_acceleration_is_low_passed():
    m = Measured(0.01)
    assert m.snapshot()[2] == 0.0 and m.snapshot()[0].tolist() == [0, 0, 0]
    m.update(state())
    m.update(state(vel=(0.1, 0, 0)))
    assert np.isclose(m.ee_acc[0], 0.2 * 10.0)
    m.update(state(vel=(0.1, 0, 0), grip=1.5))
    assert np.isclose(m.ee_acc[0], 0.8 * 2.0) and m.snapshot()[2] == 1.0
