"""The step clock: maps control ticks to time, in two modes (DESIGN §3).

Time is counted from the episode start ``t0``. With ``control_hz`` control ticks per second and
an action period ``dt``, there are ``ticks_per_step = control_hz * dt`` ticks per action step
(10 by default), tick ``n`` is due at ``t0 + n / control_hz`` and step ``k`` starts at
``t0 + k * dt`` (its first tick is ``n = k * ticks_per_step``).

- :class:`RealtimeClock` reads a monotonic clock and blocks until a tick is due. Plain
  ``time.sleep`` overshoots by up to a millisecond or more on a loaded machine, so the wait is
  hybrid: sleep until ``spin_s`` before the deadline, then spin on the clock (yielding the GIL on
  every turn so other threads, e.g. a transport callback, still run).
- :class:`SteppedClock` never sleeps: time is whatever the last waited-for tick says. Runs are
  deterministic and as fast as the caller can go.

Both take their time source by injection (``time_fn``/``sleep_fn``), so tests can drive the
realtime logic with :class:`ManualTime` instead of sleeping.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

from common.config import DEFAULT_TIMING

_DT, _HZ = DEFAULT_TIMING.dt, DEFAULT_TIMING.control_hz

__all__ = [
    "StepClock",
    "RealtimeClock",
    "SteppedClock",
    "ManualTime",
    "make_clock",
    "ticks_per_step",
    "set_thread_realtime_priority",
    "reset_thread_priority",
]


def ticks_per_step(dt: float, control_hz: float) -> int:
    """Number of control ticks in one action step; must be a positive integer."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be finite and > 0, got {dt!r}")
    if not (math.isfinite(control_hz) and control_hz > 0):
        raise ValueError(f"control_hz: must be finite and > 0, got {control_hz!r}")
    r = control_hz * dt
    n = int(round(r))
    if n < 1 or abs(r - n) > 1e-6:
        raise ValueError(f"control_hz * dt must be a positive integer (ticks per step), got {r!r}")
    return n


class StepClock:
    """Common interface: ``start``, ``now``, ``tick_time``, ``wait_tick``."""

    mode: str = ""

    def __init__(self, dt: float = _DT, control_hz: float = _HZ) -> None:
        self.ticks_per_step = ticks_per_step(dt, control_hz)
        self.dt = float(dt)
        self.control_hz = float(control_hz)
        self.period = 1.0 / self.control_hz

    def start(self) -> None:
        """Make 'now' the episode start (tick 0, step 0)."""
        raise NotImplementedError

    def now(self) -> float:
        """Seconds since :meth:`start`."""
        raise NotImplementedError

    def step_time(self) -> float:
        """Now, in step time (1.0 = one action period)."""
        return self.now() / self.dt

    def tick_time(self, n: int) -> float:
        """When tick ``n`` is due, in seconds since start."""
        return n * self.period

    def wait_tick(self, n: int) -> float:
        """Block until tick ``n`` is due; return the lateness in seconds (>= 0)."""
        raise NotImplementedError

    def monotonic(self) -> float:
        """The wall clock behind this clock, in seconds (for timing calls, not for steps)."""
        raise NotImplementedError


class RealtimeClock(StepClock):
    """Monotonic wall clock; step k starts at t0 + k·dt."""

    mode = "realtime"

    def __init__(
        self,
        dt: float = _DT,
        control_hz: float = _HZ,
        *,
        spin_s: float = 1e-3,
        time_fn: Callable[[], float] = time.perf_counter,
        sleep_fn: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(dt, control_hz)
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"spin_s: must be finite and >= 0, got {spin_s!r}")
        self.spin_s = float(spin_s)
        self._time = time_fn
        self._sleep = sleep_fn
        self._t0 = self._time()

    def start(self) -> None:
        self._t0 = self._time()

    def now(self) -> float:
        return self._time() - self._t0

    def monotonic(self) -> float:
        return self._time()

    def wait_until(self, t: float) -> float:
        """Block until ``t`` seconds after start (hybrid sleep); return the lateness."""
        target = self._t0 + t
        remaining = target - self._time()
        if remaining > self.spin_s:
            self._sleep(remaining - self.spin_s)
        now = self._time()
        while now < target:
            self._sleep(0.0)  # yields the GIL; a fake sleep advances fake time
            now = self._time()
        return now - target

    def wait_tick(self, n: int) -> float:
        return self.wait_until(self.tick_time(n))


class SteppedClock(StepClock):
    """Deterministic time: advances only when the executor waits for its next tick."""

    mode = "stepped"

    def __init__(
        self, dt: float = _DT, control_hz: float = _HZ, *, time_fn: Callable[[], float] = time.perf_counter
    ) -> None:
        super().__init__(dt, control_hz)
        self._now = 0.0
        self._time = time_fn  # wall time, for timing calls only: steps never read it

    def monotonic(self) -> float:
        return self._time()

    def start(self) -> None:
        self._now = 0.0

    def now(self) -> float:
        return self._now

    def wait_tick(self, n: int) -> float:
        self._now = max(self._now, self.tick_time(n))
        return 0.0


class ManualTime:
    """A fake monotonic time source for tests: ``time()`` and ``sleep(s)`` (which advances it).

    ``sleep(0)`` advances by ``min_sleep`` so a spinning wait always terminates.
    """

    def __init__(self, start: float = 1000.0, min_sleep: float = 1e-6) -> None:
        self.t = float(start)
        self.min_sleep = float(min_sleep)

    def time(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(float(s), self.min_sleep)

    def advance(self, s: float) -> None:
        self.t += float(s)


def make_clock(mode: str, dt: float = _DT, control_hz: float = _HZ, **kwargs) -> StepClock:
    """``"realtime"`` -> :class:`RealtimeClock` (kwargs: spin_s, time_fn, sleep_fn); ``"stepped"``
    -> :class:`SteppedClock` (kwargs: time_fn, the wall clock for timing calls)."""
    if mode == "realtime":
        return RealtimeClock(dt, control_hz, **kwargs)
    if mode == "stepped":
        extra = sorted(set(kwargs) - {"time_fn"})
        if extra:
            raise ValueError(f"mode: 'stepped' takes no clock options but time_fn, got {extra}")
        return SteppedClock(dt, control_hz, **kwargs)
    raise ValueError(f"mode: must be 'realtime' or 'stepped', got {mode!r}")


def set_thread_realtime_priority(priority: int = 10) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority`` (Linux); False if not permitted.

    On a busy machine the ordinary scheduler wakes a sleeping control loop several milliseconds
    late now and then; a FIFO thread preempts ordinary ones at once. The loop sleeps most of each
    period, so it takes little from other work (and the kernel's RT throttling bounds it anyway).
    Threads and processes started *after* this call inherit the policy: start them first.
    """
    if not 1 <= int(priority) <= 99:
        raise ValueError(f"priority: must be in [1, 99], got {priority!r}")
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (PermissionError, OSError):
        return False
    return True


def reset_thread_priority() -> None:
    """Return the calling thread to the ordinary scheduler (no-op where unsupported)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (PermissionError, OSError):
            pass
