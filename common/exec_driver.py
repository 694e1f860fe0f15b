"""The executor's side of the driver: every call timed and guarded, and the fault latch.

:class:`DriverGuard` times each driver call against the watchdog budget, turns an exception into
a fault, runs the following-error check and holds the latched fault with the state of the stop
that follows it. :class:`Measured` keeps the last usable measurement. A fault is found here and
latched by the executor (``on_fault``), which drops the plan and builds the fault's position.

The guard shares the executor's re-entrant lock: driver calls are made with or without it held
(``command``/``advance`` without), and the guard takes it for its own state.
"""

from __future__ import annotations

import collections
import logging
import math
from typing import Callable

import numpy as np

from common.clock import StepClock
from common.exec_config import ExecutorConfig
from common.exec_types import DRIVER_CALLS, DriverFault
from common.robot import RobotState

log = logging.getLogger("lago.executor")

FAILED = object()  # what a driver call that raised returns


def finite_state(st) -> bool:
    """A usable measurement: the RobotState fields with the right shapes, all finite."""
    try:
        pos = np.asarray(st.ee_pos, dtype=np.float64)
        r6 = np.asarray(st.ee_rot6d, dtype=np.float64)
        vel = np.asarray(st.ee_vel, dtype=np.float64)
        g = float(st.gripper)
    except (AttributeError, TypeError, ValueError):
        return False
    return (
        pos.shape == (3,)
        and r6.shape == (6,)
        and vel.shape == (3,)
        and bool(np.all(np.isfinite(pos)))
        and bool(np.all(np.isfinite(r6)))
        and bool(np.all(np.isfinite(vel)))
        and math.isfinite(g)
    )


def describe(st) -> str:
    """A measurement in one short line, for a fault's reason."""
    try:
        return (
            f"ee_pos={np.asarray(st.ee_pos).tolist()} ee_vel={np.asarray(st.ee_vel).tolist()} gripper={st.gripper!r}"
        )[:200]
    except Exception:  # noqa: BLE001 - only for the message
        return repr(st)[:200]


class Measured:
    """The last usable measurement of an episode and its low-passed acceleration."""

    def __init__(self, control_period_s: float) -> None:
        self._h = control_period_s
        self.state: RobotState | None = None
        self.ee_acc = np.zeros(3)
        self._prev_vel: np.ndarray | None = None

    def update(self, st: RobotState) -> None:
        self.state = st
        vel = np.asarray(st.ee_vel, dtype=np.float64)
        if not np.all(np.isfinite(vel)):
            return
        if self._prev_vel is not None:
            raw = (vel - self._prev_vel) / self._h
            self.ee_acc = 0.8 * self.ee_acc + 0.2 * raw  # low-pass: raw differences are noisy
        self._prev_vel = vel.copy()

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(ee_pos, ee_vel, gripper clipped to [0, 1]) copies; zeros before the first."""
        st = self.state
        if st is None:
            return np.zeros(3), np.zeros(3), 0.0
        grip = float(min(max(st.gripper, 0.0), 1.0)) if math.isfinite(st.gripper) else 0.0
        return np.array(st.ee_pos, dtype=np.float64), np.array(st.ee_vel, dtype=np.float64), grip


class DriverGuard:
    """Driver calls timed against the watchdog budget; the latched fault and its stop.

    Kept across episodes: a fault outlives its episode, and the timing covers every call.
    ``counters``: the executor's counter dict. ``on_fault(call, kind, reason)``: latch a fault
    found here (the executor's latch, which calls :meth:`latch`).
    """

    def __init__(
        self,
        cfg: ExecutorConfig,
        clock: StepClock,
        lock,
        counters: dict[str, int],
        simulated: bool,
        on_fault: Callable[[str, str, str], None],
    ) -> None:
        self.cfg = cfg
        self._clock = clock
        self._lock = lock
        self._counters = counters
        self._on_fault = on_fault
        self._budget_s = cfg.driver_budget_ms / 1e3
        self._budgeted = {"read_state", "command"} | (set() if simulated else {"advance"})
        self._call_s: dict[str, collections.deque] = {c: collections.deque(maxlen=1000) for c in DRIVER_CALLS}
        self._new_ms: dict[str, list[float]] = {c: [] for c in DRIVER_CALLS}
        self._over_by_call = {c: 0 for c in DRIVER_CALLS}
        self._tick_over: tuple[str, float] | None = None  # the slowest over-budget call of this tick
        self._over_streak = 0
        self._last_warn = -math.inf
        self.fault: DriverFault | None = None
        self.stop_cmds = False  # the stop after a fault still commands (the driver accepts commands)
        self.stopped = False  # the stop after a fault is complete
        self.start_episode()

    def start_episode(self) -> None:
        self._follow_since: float | None = None  # clock time the following error went over its bound
        self._follow_max = 0.0

    # ------------------------------------------------------------------ calls and the watchdog
    def call(self, name: str, fn, *args):
        """Call the driver, timed; an exception latches a fault and returns ``FAILED``."""
        t0 = self._clock.monotonic()
        try:
            out = fn(*args)
        except Exception as exc:  # any driver error: stop safely, never crash the loop
            self._record(name, self._clock.monotonic() - t0)
            with self._lock:
                if self.fault is None:
                    self._on_fault(name, "raised", f"{name}() raised {type(exc).__name__}: {exc}")
                else:
                    log.error(
                        "episode %d: %s() raised %s during the stop: %s",
                        self.fault.episode,
                        name,
                        type(exc).__name__,
                        exc,
                    )
                if name in ("command", "advance"):
                    self.end_stop()  # the driver no longer takes commands: what it last accepted is the hold
            return FAILED
        self._record(name, self._clock.monotonic() - t0)
        return out

    def _record(self, name: str, seconds: float) -> None:
        with self._lock:
            ms = seconds * 1e3
            self._call_s[name].append(seconds)
            new = self._new_ms[name]
            if len(new) < 4096:
                new.append(ms)
            if name in self._budgeted and seconds > self._budget_s:
                self._counters["driver_over_budget"] += 1
                self._over_by_call[name] += 1
                if self._tick_over is None or ms > self._tick_over[1]:
                    self._tick_over = (name, ms)
                now = self._clock.monotonic()
                if now - self._last_warn >= 1.0:
                    self._last_warn = now
                    log.warning(
                        "driver watchdog: %s() took %.1f ms, over the %.1f ms budget (%d calls over it so far; "
                        "policy %s)",
                        name,
                        ms,
                        self.cfg.driver_budget_ms,
                        sum(self._over_by_call.values()),
                        self.cfg.watchdog_policy,
                    )

    def begin_tick(self) -> None:
        self._tick_over = None

    def end_tick(self) -> None:
        """The watchdog's verdict on the tick: with ``abort`` on the realtime clock, a fault after
        ``watchdog_abort_after`` consecutive ticks with a call over the budget."""
        over = self._tick_over
        self._over_streak = self._over_streak + 1 if over is not None else 0
        cfg = self.cfg
        if (
            over is not None
            and self.fault is None
            and cfg.watchdog_policy == "abort"
            and cfg.mode == "realtime"
            and self._over_streak >= cfg.watchdog_abort_after
        ):
            self._on_fault(
                over[0],
                "over_budget",
                f"watchdog: {over[0]}() took {over[1]:.1f} ms, over the {cfg.driver_budget_ms:g} ms budget, "
                f"on {self._over_streak} consecutive ticks",
            )

    def following_error(self, ee_pos, cmd_pos: np.ndarray) -> bool:
        """The servo controller's following-error check: True (and latched) once the measured end
        effector has been more than ``following_error_m`` from the last command for
        ``following_error_s``. Whatever the chunks say: a robot that does not go where it is
        told (a collision, a forged command it cannot follow, a driver that lost its servo) is
        stopped from the command stream, like any driver fault."""
        cfg = self.cfg
        err = float(np.linalg.norm(np.asarray(ee_pos, dtype=np.float64) - cmd_pos))
        if err <= cfg.following_error_m:
            self._follow_since = None
            return False
        now = self._clock.now()
        if self._follow_since is None:
            self._follow_since = now
        self._follow_max = max(self._follow_max, err)
        if now - self._follow_since < cfg.following_error_s:
            return False
        self._counters["following_error_stops"] += 1
        self._on_fault(
            "following",
            "following_error",
            f"following error: the end effector was {err:.3f} m from the command (up to "
            f"{self._follow_max:.3f} m), over the {cfg.following_error_m:g} m bound for "
            f"{now - self._follow_since:.2f} s",
        )
        return True

    # ------------------------------------------------------------------ the latch
    def latch(self, fault: DriverFault, can_brake: bool) -> None:
        """Latch ``fault`` (none may be latched) and start the stop: a driver whose state cannot
        be read still takes commands, so the stop brakes within the limits (if there is a command
        stream to brake, ``can_brake``); one whose command() raised does not: the last command it
        accepted is the hold."""
        self.fault = fault
        self._counters["driver_faults"] += 1
        log.error("episode %d tick %d: driver fault, stopping: %s", fault.episode, fault.tick, fault.reason)
        self.stop_cmds = not (fault.kind == "raised" and fault.call in ("command", "advance"))
        self.stopped = not can_brake or not self.stop_cmds

    def end_stop(self) -> None:
        """Nothing (more) to brake: the stop is complete, with no further command."""
        self.stop_cmds = False
        self.stopped = True

    def clear(self) -> DriverFault | None:
        """Clear the latched fault once its stop is complete; returns it, or None."""
        f = self.fault
        if f is None:
            return None
        if not self.stopped:
            raise RuntimeError("clear_fault: the stop after the fault is still running")
        self.fault = None
        self.stopped = False
        self.stop_cmds = False
        self._over_streak = 0
        log.warning("driver fault cleared: %s", f.reason)
        return f

    # ------------------------------------------------------------------ timing reports
    def timing(self) -> dict[str, dict[str, float]]:
        """Per driver call over its last 1000 calls: ``n``, ``p50_ms``, ``p99_ms``, ``max_ms``, and
        ``over_budget`` (calls over the budget since the executor was made)."""
        with self._lock:
            out = {}
            for c, d in self._call_s.items():
                a = np.asarray(d, dtype=np.float64) * 1e3
                p50, p99 = np.percentile(a, [50, 99]) if a.size else (0.0, 0.0)
                out[c] = {
                    "n": float(a.size),
                    "p50_ms": float(p50),
                    "p99_ms": float(p99),
                    "max_ms": float(a.max()) if a.size else 0.0,
                    "over_budget": float(self._over_by_call[c]),
                }
            return out

    def pop_samples(self) -> dict[str, list[float]]:
        """Durations (ms) of the driver calls since the last call, per call (for telemetry)."""
        with self._lock:
            out = {c: v for c, v in self._new_ms.items() if v}
            self._new_ms = {c: [] for c in DRIVER_CALLS}
            return out
