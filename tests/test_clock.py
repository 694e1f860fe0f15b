"""Step clock: tick arithmetic, stepped determinism, the hybrid realtime wait."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.clock import ManualTime, RealtimeClock, SteppedClock, make_clock, ticks_per_step


def test_ticks_per_step_and_validation():
    assert ticks_per_step(0.1, 100.0) == 10
    assert ticks_per_step(0.05, 200.0) == 10
    assert ticks_per_step(0.1, 10.0) == 1
    with pytest.raises(ValueError, match="ticks per step"):
        ticks_per_step(0.1, 95.0)
    with pytest.raises(ValueError, match="dt"):
        ticks_per_step(0.0, 100.0)
    with pytest.raises(ValueError, match="control_hz"):
        ticks_per_step(0.1, float("nan"))
    with pytest.raises(ValueError, match="mode"):
        make_clock("wallclock")


def test_stepped_clock_advances_only_when_waited_and_never_sleeps():
    c = SteppedClock(0.1, 100.0)
    c.start()
    assert c.now() == 0.0
    t_wall = time.perf_counter()
    for n in range(1, 20_001):
        assert c.wait_tick(n) == 0.0
    assert time.perf_counter() - t_wall < 1.0  # 200 s of clock time, no sleeping
    assert c.now() == pytest.approx(200.0)
    assert c.step_time() == pytest.approx(2000.0)
    # waiting for an earlier tick never moves time back
    c.wait_tick(5)
    assert c.now() == pytest.approx(200.0)


def test_realtime_clock_hybrid_wait_with_manual_time():
    mt = ManualTime(start=50.0)
    sleeps: list[float] = []

    def sleep(s: float) -> None:
        sleeps.append(s)
        mt.sleep(s)

    c = RealtimeClock(0.1, 100.0, spin_s=0.002, time_fn=mt.time, sleep_fn=sleep)
    c.start()
    late = c.wait_tick(3)  # due at 30 ms
    assert mt.time() - 50.0 >= 0.03
    assert 0.0 <= late < 1e-5
    # one coarse sleep to 2 ms before the deadline, then short spins
    assert sleeps[0] == pytest.approx(0.028)
    assert all(s == 0.0 for s in sleeps[1:]) and len(sleeps) > 1
    assert c.step_time() == pytest.approx(0.3, abs=1e-4)
    # a tick already overdue returns at once with its lateness
    mt.advance(0.5)
    n_sleeps = len(sleeps)
    late = c.wait_tick(10)
    assert late == pytest.approx(0.53 - 0.1, abs=1e-4)
    assert len(sleeps) == n_sleeps


def test_realtime_clock_real_short_run():
    c = RealtimeClock(0.1, 100.0, spin_s=1e-3)
    c.start()
    stamps = []
    for n in range(1, 41):  # 0.4 s
        c.wait_tick(n)
        stamps.append(c.now())
    stamps = np.asarray(stamps)
    # never early, and on a shared 2-core machine within a generous bound of the schedule
    assert np.all(stamps >= np.arange(1, 41) * 0.01)
    assert stamps[-1] == pytest.approx(0.4, abs=0.05)
    assert np.median(stamps - np.arange(1, 41) * 0.01) < 5e-3


def test_realtime_clock_rejects_bad_spin():
    with pytest.raises(ValueError, match="spin_s"):
        RealtimeClock(spin_s=-1.0)
    with pytest.raises(ValueError, match="stepped"):
        make_clock("stepped", spin_s=1e-3)
