"""The executor's parameters (:class:`ExecutorConfig`) and their checks.

Every default that the stack config also has (timing, limits, watchdog) is taken from the stack
config models in ``common.config``, so each default is written once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from common.clock import ticks_per_step
from common.config import DEFAULT_LIMITS as _LIMITS
from common.config import DEFAULT_TIMING as _TIMING
from common.config import DEFAULT_WATCHDOG as _WATCHDOG

#: stack-config fields that have an ExecutorConfig field of the same name (from_stack copies them)
_TIMING_KEYS = ("dt", "control_hz", "T_p", "T_o", "T_a", "T_f")
#: WatchdogConfig field -> ExecutorConfig field
_WATCHDOG_KEYS = {"budget_ms": "driver_budget_ms", "policy": "watchdog_policy", "abort_after": "watchdog_abort_after"}


@dataclass(frozen=True)
class ExecutorConfig:
    """Executor parameters (defaults = the project conventions)."""

    dt: float = _TIMING.dt  # action period, s
    control_hz: float = _TIMING.control_hz  # control-loop rate; control_hz * dt must be an integer
    T_p: int = _TIMING.T_p  # chunk length
    T_o: int = _TIMING.T_o  # observation history carried by a request
    T_a: int = _TIMING.T_a  # nominal actions executed per chunk
    T_f: int = _TIMING.T_f  # future-action condition length
    workspace_lo: tuple[float, float, float] = tuple(_LIMITS.workspace_lo)
    workspace_hi: tuple[float, float, float] = tuple(_LIMITS.workspace_hi)
    v_max: float = _LIMITS.v_max  # m/s per axis
    a_max: float = _LIMITS.a_max  # m/s^2 per axis
    a_face: float = _LIMITS.a_face  # m/s^2: the braking toward the workspace faces (above a_max: a_max)
    face_margin: float = _LIMITS.face_margin  # m: commands keep this far inside the box
    w_max: float = _LIMITS.w_max  # rad/s: the commanded orientation's turn rate
    max_tilt: float | None = _LIMITS.max_tilt  # rad: the tool axis's cone around world -z (None: off)
    usable_len: int | None = None  # a chunk with δ > usable_len is stale; default T_p - 1
    td_percentile: float = 90.0  # T_d = ceil(percentile of recent δ)
    td_window: int = 20  # how many recent δ the estimate uses
    td_initial: int = 1  # T_d before any δ was measured
    mode: str = "realtime"  # "realtime" | "stepped"
    stepped_delay: int = 0  # stepped mode: the chunk for step t takes effect at t + d
    #: realtime: requests announce t + max(T_d, 1) as their effect step, with the plan's state
    #: there, so the planner and refiner start the chunk where it will join the plan (docs/
    #: ARCHITECTURE.md, "The realtime splice"). False: nothing announced; they predict it from
    #: the newest exec/state
    predict_effect: bool = True
    #: realtime: a refined answer that arrives after its announced step started from the plan's
    #: state at that step, not where the plan is on arrival. It is joined C² to the plan in force
    #: there, the difference faded out by a quintic over this many steps (0: spliced as it is,
    #: and the command chases the jump at the acceleration bound)
    late_join_steps: float = 4.0
    #: realtime: until the episode's first answer the robot holds still, so the observation it
    #: answers is still current however late it comes. That answer takes effect as if on time:
    #: its actions are shifted by its lateness instead of that many being dropped (its boundary
    #: records the shift as ``held``). False: dropped like any late answer's
    first_answer_waits: bool = True
    forced_shift: int = 0  # A^c taken from steps t+s .. t+s+T_f-1 (experiments)
    action_abs_max: float = 10.0  # a chunk value beyond this is rejected (the wire bound)
    spin_s: float = 1e-3  # realtime clock: spin this long before each deadline instead of sleeping
    rt_priority: int = 0  # realtime: run() puts its thread under SCHED_FIFO at this priority (0 = off)
    keep_requests: int = 64  # answered/abandoned request ids remembered (duplicates, late answers)
    driver_budget_ms: float = _WATCHDOG.budget_ms  # watchdog: a driver call's budget
    watchdog_policy: str = _WATCHDOG.policy  # "degrade" | "abort"
    watchdog_abort_after: int = _WATCHDOG.abort_after  # consecutive over-budget ticks before "abort"
    following_error_m: float = _LIMITS.following_error_m  # measured vs commanded position bound, m
    following_error_s: float = _LIMITS.following_error_s  # ... held this long (s) before the stop

    def __post_init__(self) -> None:
        ticks_per_step(self.dt, self.control_hz)  # raises ValueError naming dt / control_hz
        for name in ("T_p", "T_o", "T_a", "T_f", "td_window", "keep_requests"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if self.T_p < 2:
            raise ValueError(f"T_p: must be >= 2, got {self.T_p}")
        if self.T_a > self.T_p:
            raise ValueError(f"T_a: must be <= T_p ({self.T_p}), got {self.T_a}")
        if self.T_f > self.T_p:
            raise ValueError(f"T_f: must be <= T_p ({self.T_p}), got {self.T_f}")
        lo = np.asarray(self.workspace_lo, dtype=np.float64)
        hi = np.asarray(self.workspace_hi, dtype=np.float64)
        if lo.shape != (3,) or not np.all(np.isfinite(lo)):
            raise ValueError(f"workspace_lo: must be 3 finite numbers, got {self.workspace_lo!r}")
        if hi.shape != (3,) or not np.all(np.isfinite(hi)):
            raise ValueError(f"workspace_hi: must be 3 finite numbers, got {self.workspace_hi!r}")
        if np.any(hi <= lo):
            raise ValueError("workspace_hi: must be > workspace_lo on every axis")
        for name in ("v_max", "a_max", "a_face", "w_max", "action_abs_max", "following_error_m", "following_error_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
        if self.max_tilt is not None and not (math.isfinite(self.max_tilt) and 0 < self.max_tilt <= math.pi):
            raise ValueError(f"max_tilt: must be None or in (0, pi], got {self.max_tilt!r}")
        if not (math.isfinite(self.face_margin) and self.face_margin >= 0):
            raise ValueError(f"face_margin: must be finite and >= 0, got {self.face_margin!r}")
        if np.any(hi - lo <= 2.0 * self.face_margin):
            raise ValueError("face_margin: must leave a box (2 * margin < workspace_hi - workspace_lo)")
        u = self.usable
        if not 0 <= u <= self.T_p - 1:
            raise ValueError(f"usable_len: must be in [0, T_p - 1 = {self.T_p - 1}], got {self.usable_len}")
        if not (0.0 <= self.td_percentile <= 100.0):
            raise ValueError(f"td_percentile: must be in [0, 100], got {self.td_percentile}")
        if not 0 <= self.td_initial <= self.T_a - 1:
            raise ValueError(f"td_initial: must be in [0, T_a - 1 = {self.T_a - 1}], got {self.td_initial}")
        if self.mode not in ("realtime", "stepped"):
            raise ValueError(f"mode: must be 'realtime' or 'stepped', got {self.mode!r}")
        if not 0 <= self.stepped_delay <= u:
            raise ValueError(f"stepped_delay: must be in [0, usable_len = {u}], got {self.stepped_delay}")
        if self.forced_shift < 0 or self.forced_shift + self.T_f > self.T_p:
            raise ValueError(f"forced_shift: must be in [0, T_p - T_f], got {self.forced_shift}")
        if not (math.isfinite(self.spin_s) and self.spin_s >= 0):
            raise ValueError(f"spin_s: must be finite and >= 0, got {self.spin_s}")
        if not (math.isfinite(self.late_join_steps) and self.late_join_steps >= 0):
            raise ValueError(f"late_join_steps: must be finite and >= 0, got {self.late_join_steps!r}")
        if not 0 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority: must be in [0, 99], got {self.rt_priority}")
        if not (math.isfinite(self.driver_budget_ms) and self.driver_budget_ms > 0):
            raise ValueError(f"driver_budget_ms: must be finite and > 0, got {self.driver_budget_ms!r}")
        if self.watchdog_policy not in ("degrade", "abort"):
            raise ValueError(f"watchdog_policy: must be 'degrade' or 'abort', got {self.watchdog_policy!r}")
        if not isinstance(self.watchdog_abort_after, (int, np.integer)) or self.watchdog_abort_after < 1:
            raise ValueError(f"watchdog_abort_after: must be an integer >= 1, got {self.watchdog_abort_after!r}")

    @property
    def usable(self) -> int:
        """The usable length actually in force (usable_len, or T_p - 1)."""
        return self.T_p - 1 if self.usable_len is None else int(self.usable_len)

    @property
    def ticks_per_step(self) -> int:
        return ticks_per_step(self.dt, self.control_hz)

    @classmethod
    def from_stack(cls, timing, limits, watchdog=None, **overrides) -> "ExecutorConfig":
        """Build from ``common.config``'s TimingConfig, LimitsConfig and WatchdogConfig: every
        limit the executor has a field for is taken by name, so a new ``LimitsConfig`` field with
        an executor counterpart needs no line here."""
        names = {f.name for f in fields(cls)}
        kw = {name: getattr(timing, name) for name in _TIMING_KEYS}
        for name, value in dict(limits).items():
            if name in names:
                if name.startswith("workspace"):
                    kw[name] = tuple(float(x) for x in value)
                else:
                    kw[name] = None if value is None else float(value)
        if watchdog is not None:
            kw.update({ours: getattr(watchdog, theirs) for theirs, ours in _WATCHDOG_KEYS.items()})
        kw.update(overrides)
        return cls(**kw)
