"""The robot-agnostic executor: it owns time (DESIGN §3).

The executor runs the control loop over a :class:`common.robot.Robot`. Each control tick it
reads the robot state, follows the committed plan at the tick's step time, clamps the command to
the workspace and to the per-axis velocity/acceleration limits, sends it, and lets one control
period pass. At step starts it records an observation and decides when to ask for a new chunk
(the paper's eq. 4: ``t = t⁻ + (T_a − T_d)``), producing a :class:`Request`. Answers come back
through :meth:`Executor.submit_chunk` (from any thread); the executor measures
``δ = effect step − t``, drops the first δ actions and splices the rest into the plan.

No transport here: requests, chunks, the state snapshot and the logs are plain Python/numpy
values; a server wires them to topics.

Policies worth knowing:

- At most one request is in flight. When eq. 4 says "ask" while the previous answer is still
  out (T_d > T_a / 2), the next request goes out at the step start after that answer is
  processed. A request that ends without a usable chunk (invalid answer, stale, past its
  ``deadline_step`` unanswered, or :meth:`Executor.abandon_pending`) is retried at the next step
  start.
- δ is measured on this executor's tick counter only (never on another host's clock). In
  realtime mode a chunk handed in while tick ``n`` is next takes effect at step
  ``ceil(n / ticks_per_step)``, so δ >= 1; in stepped mode exactly at ``t + stepped_delay``.
- Starvation is the plan running out after something was committed; the wait before an
  episode's first chunk (or before a new chunk's effect step) is a hold, not starvation.
- Commands: position follows the plan with feed-forward and a braking-curve correction, under
  hard per-axis bounds (acceleration, velocity, and a braking envelope at each workspace face);
  rot6d is re-orthonormalized (a degenerate one holds the previous orientation); the gripper is
  clipped to [0, 1]; nothing non-finite reaches the robot.

Step time: 1.0 = one action period Δt; tick ``n`` is at step time ``n / ticks_per_step``.
Action ``k`` of the plan is the target at step time ``k``; between integer steps a plain chunk is
interpolated linearly, a refined chunk is evaluated as its continuous trajectory.

Thread model: one control thread calls :meth:`tick` (or :meth:`run`); other threads may call
:meth:`submit_chunk`, :meth:`state`, :meth:`pop_requests`, :meth:`waiting_for_chunk` and
:meth:`wait_for_chunk`. Every plan change happens on the control thread.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from common.config import LimitsConfig, WatchdogConfig
from common.clock import (
    StepClock,
    make_clock,
    reset_thread_priority,
    set_thread_realtime_priority,
    ticks_per_step,
)
from common.robot import ACTION_DIM, Observation, Robot, RobotState
from common.trajectory import Trajectory, command_pva, plan_pva

__all__ = [
    "ExecutorConfig",
    "Request",
    "ExecutorState",
    "BoundaryRecord",
    "TickResult",
    "Executor",
    "FLAG_NAMES",
    "FLAG_CLAMP_WORKSPACE",
    "FLAG_CLAMP_VEL",
    "FLAG_CLAMP_ACC",
    "FLAG_CLAMP_GRIPPER",
    "FLAG_ROT_FALLBACK",
    "FLAG_STARVING",
    "FLAG_NO_PLAN",
    "FLAG_LATE",
    "FLAG_NONFINITE",
    "FLAG_SPLICE",
    "FLAG_FAULT",
    "DriverFault",
    "DriverFaultError",
    "DRIVER_CALLS",
]

log = logging.getLogger("lago.executor")

#: the Robot calls the executor makes, each timed by the watchdog
DRIVER_CALLS = ("read_state", "observe", "command", "advance")

# Per-tick log flags (bit mask).
FLAG_CLAMP_WORKSPACE = 1 << 0  # the plan's target lay outside the workspace box
FLAG_CLAMP_VEL = 1 << 1  # the velocity limit or the workspace braking envelope cut the motion
FLAG_CLAMP_ACC = 1 << 2  # the acceleration limit cut the motion
FLAG_CLAMP_GRIPPER = 1 << 3  # gripper target outside [0, 1]
FLAG_ROT_FALLBACK = 1 << 4  # degenerate rot6d: previous orientation held
FLAG_STARVING = 1 << 5  # nothing committed for this time (after something was): braking to a hold
FLAG_NO_PLAN = 1 << 6  # the plan has not started yet (first chunk pending, or effect step ahead)
FLAG_LATE = 1 << 7  # realtime: the tick started more than one period late
FLAG_NONFINITE = 1 << 8  # the plan produced a non-finite value: previous command held
FLAG_SPLICE = 1 << 9  # a chunk was committed on this tick
FLAG_FAULT = 1 << 10  # a driver fault is latched: a stop command from the command stream alone

FLAG_NAMES = {
    FLAG_CLAMP_WORKSPACE: "clamp_workspace",
    FLAG_CLAMP_VEL: "clamp_vel",
    FLAG_CLAMP_ACC: "clamp_acc",
    FLAG_CLAMP_GRIPPER: "clamp_gripper",
    FLAG_ROT_FALLBACK: "rot_fallback",
    FLAG_STARVING: "starving",
    FLAG_NO_PLAN: "no_plan",
    FLAG_LATE: "late",
    FLAG_NONFINITE: "nonfinite",
    FLAG_SPLICE: "splice",
    FLAG_FAULT: "fault",
}
_CLAMP_MASK = (
    FLAG_CLAMP_WORKSPACE | FLAG_CLAMP_VEL | FLAG_CLAMP_ACC | FLAG_CLAMP_GRIPPER | FLAG_ROT_FALLBACK | FLAG_NONFINITE
)

_EPS = 1e-9
_MIN_DT = 1e-6  # s: the shortest interval the limits are computed over (two commands at one instant)
_COUNTER_NAMES = (
    "ticks",
    "requests",
    "requests_lost",
    "chunks_received",
    "chunks_accepted",
    "chunks_stale",
    "rejected_invalid",
    "rejected_unknown",
    "rejected_old",
    "rejected_duplicate",
    "rejected_horizon",
    "starvation_events",
    "starvation_ticks",
    "clamps",
    "late_ticks",
    "skipped_ticks",
    "wait_polls",
    "driver_over_budget",
    "driver_faults",
    "following_error_stops",
)
_WATCHDOG = WatchdogConfig()  # the defaults live in the stack config model
_LIMITS = LimitsConfig()


# =========================================================================== configuration


@dataclass(frozen=True)
class ExecutorConfig:
    """Executor parameters (defaults = the project conventions)."""

    dt: float = 0.1  # action period, s
    control_hz: float = 100.0  # control-loop rate; control_hz * dt must be an integer
    T_p: int = 16  # chunk length
    T_o: int = 2  # observation history carried by a request
    T_a: int = 8  # nominal actions executed per chunk
    T_f: int = 4  # future-action condition length
    workspace_lo: tuple[float, float, float] = (0.25, -0.45, 0.02)
    workspace_hi: tuple[float, float, float] = (0.80, 0.45, 0.60)
    v_max: float = 0.6  # m/s per axis
    a_max: float = 3.0  # m/s^2 per axis
    usable_len: int | None = None  # a chunk with δ > usable_len is stale; default T_p - 1
    td_percentile: float = 90.0  # T_d = ceil(percentile of recent δ)
    td_window: int = 20  # how many recent δ the estimate uses
    td_initial: int = 1  # T_d before any δ was measured
    mode: str = "realtime"  # "realtime" | "stepped"
    stepped_delay: int = 0  # stepped mode: the chunk for step t takes effect at t + d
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
        for name in ("v_max", "a_max", "action_abs_max", "following_error_m", "following_error_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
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
        """Build from ``common.config`` TimingConfig/LimitsConfig/WatchdogConfig-like objects."""
        kw = {name: getattr(timing, name) for name in ("dt", "control_hz", "T_p", "T_o", "T_a", "T_f")}
        kw.update(
            workspace_lo=tuple(limits.workspace_lo),
            workspace_hi=tuple(limits.workspace_hi),
            v_max=float(limits.v_max),
            a_max=float(limits.a_max),
        )
        for name in ("following_error_m", "following_error_s"):
            if hasattr(limits, name):
                kw[name] = float(getattr(limits, name))
        if watchdog is not None:
            kw.update(driver_budget_ms=float(watchdog.budget_ms), watchdog_policy=str(watchdog.policy),
                      watchdog_abort_after=int(watchdog.abort_after))
        kw.update(overrides)
        return cls(**kw)


# =========================================================================== I/O values


@dataclass(frozen=True)
class Request:
    """What inference needs for one chunk (maps onto ``messages.PolicyRequest``)."""

    request_id: int
    episode: int
    obs_step: int
    observations: np.ndarray  # (T_o, D_o) float32, steps obs_step-T_o+1 .. obs_step
    images: dict[str, np.ndarray]  # camera -> (T_o, H, W, 3) uint8
    future_actions: np.ndarray | None  # A^c, (T_f, 10) float32, or None
    deadline_step: int  # a chunk taking effect after this step is stale
    #: the step the answer will take effect at when the executor knows it in advance (stepped
    #: clock: t + d); None in realtime, where it depends on when the answer arrives
    effect_step: int | None = None
    #: with ``effect_step``: (3, 10) value, velocity, acceleration of the plan there (step time)
    effect_pva: np.ndarray | None = None


@dataclass(frozen=True)
class DriverFault:
    """A latched driver fault: the call that failed, how, and where in the episode."""

    call: str  # one of DRIVER_CALLS, or an episode-API call reported by the shell ("reset", "done")
    kind: str  # "raised" | "nonfinite" | "over_budget" | "following_error"
    reason: str  # one line for logs and the episode's end event; names the call
    episode: int
    tick: int  # the tick that was running
    step_time: float


class DriverFaultError(RuntimeError):
    """Raised by :meth:`Executor.start_episode` while a fault is latched (or when the start read fails)."""

    def __init__(self, fault: DriverFault):
        super().__init__(fault.reason)
        self.fault = fault


_FAILED = object()  # a driver call that raised


@dataclass(frozen=True)
class BoundaryRecord:
    """One chunk boundary (for the CON metric and debugging)."""

    request_id: int
    obs_step: int  # t
    effect_step: int  # first step the chunk drives (t + δ)
    delta: int
    accepted: bool  # False: stale
    arrival_step_time: float  # step time when submit_chunk was called
    committed: np.ndarray | None  # (T_f, 10) committed plan for steps t..t+T_f-1 before the splice
    condition: np.ndarray | None  # A^c sent with the request (shifted when forced_shift > 0)
    new: np.ndarray  # (T_f, 10) the new chunk's first T_f actions (steps t..t+T_f-1)
    goal: np.ndarray  # (3,)
    refined: bool  # a continuous trajectory was given
    meta: dict


@dataclass(frozen=True)
class ExecutorState:
    """Snapshot for ``exec/state`` (field names follow ``messages.ExecState``)."""

    episode: int
    step: int  # current step (the one the next tick belongs to)
    step_time: float  # the next tick's step time
    ee_pos: np.ndarray  # (3,) measured
    ee_vel: np.ndarray  # (3,) measured
    ee_acc: np.ndarray  # (3,) finite difference of the measured velocity, low-passed
    gripper: float  # measured, clipped to [0, 1]
    cmd_pos: np.ndarray  # (3,) last commanded position
    cmd_vel: np.ndarray  # (3,) last commanded velocity (m/s)
    cmd_acc: np.ndarray  # (3,) last commanded acceleration (m/s^2)
    committed_start_step: int
    committed: np.ndarray  # (n, 10) committed actions for steps committed_start_step, ...
    committed_traj: Trajectory | None  # refined trajectory of the active chunk, if any
    active_chunk: int  # request id of the chunk driving the current step, -1 if none
    delta_last: int  # -1 before the first chunk
    t_d: int
    delta_hist: list[int]  # delta_hist[k] = chunks with δ = k; last bin: δ > usable_len
    goal: np.ndarray | None  # the latest accepted goal
    waiting: bool  # stepped mode: the loop is held until the pending chunk arrives
    in_flight: int  # request id awaiting an answer, -1 if none
    counters: dict[str, int]
    last_request_id: int = -1  # the newest request id issued, -1 if none
    fault: DriverFault | None = None  # the latched driver fault, if any


class StreamPosition(NamedTuple):
    """The executor's own episode, step and newest issued request id (``ChunkOrder``'s state)."""

    episode: int
    step: int
    last_request_id: int  # -1: none issued yet
    stamp_ns: int  # when it was read (monotonic): always current


@dataclass(frozen=True)
class TickResult:
    """What one :meth:`Executor.tick` call did."""

    advanced: bool  # False: stepped mode is waiting for a chunk (nothing commanded)
    tick: int  # the tick index handled (or waited on)
    step_time: float
    request: Request | None  # a request made on this tick
    command: np.ndarray | None  # the 10-D command sent


@dataclass
class _Pending:
    request: Request
    condition: np.ndarray | None
    aligned: np.ndarray | None  # committed plan for steps t..t+T_f-1 when the request was made
    answered: bool = False
    abandoned: bool = False


@dataclass
class _Arrival:
    request_id: int
    obs_step: int
    actions: np.ndarray | None
    trajectory: Trajectory | None
    goal: np.ndarray
    meta: dict
    arrival_step_time: float


@dataclass
class _Span:
    """A refined trajectory in the plan, in force for start <= τ (< end, or <= end if closed)."""

    start: float
    end: float
    closed: bool
    traj: Trajectory
    chunk: int


@dataclass
class _Log:
    t: list = field(default_factory=list)
    tau: list = field(default_factory=list)
    step: list = field(default_factory=list)
    cmd: list = field(default_factory=list)
    ee_pos: list = field(default_factory=list)
    chunk: list = field(default_factory=list)
    flags: list = field(default_factory=list)


# =========================================================================== executor


class Executor:
    """Drives a :class:`Robot` from committed chunks; see the module docstring."""

    def __init__(
        self,
        robot: Robot,
        config: ExecutorConfig | None = None,
        clock: StepClock | None = None,
        on_request: Callable[[Request], None] | None = None,
    ) -> None:
        if not isinstance(robot, Robot):
            raise ValueError(f"robot: expected a common.robot.Robot, got {type(robot).__name__}")
        self.cfg = config or ExecutorConfig()
        cfg = self.cfg
        if clock is None:
            clock = (
                make_clock("realtime", cfg.dt, cfg.control_hz, spin_s=cfg.spin_s)
                if cfg.mode == "realtime"
                else make_clock("stepped", cfg.dt, cfg.control_hz)
            )
        if clock.mode != cfg.mode:
            raise ValueError(f"clock: a {clock.mode!r} clock for a {cfg.mode!r} executor")
        if clock.ticks_per_step != cfg.ticks_per_step or abs(clock.dt - cfg.dt) > 1e-12:
            raise ValueError("clock: dt/control_hz differ from the executor config")
        self.robot = robot
        self.clock = clock
        self.on_request = on_request
        self._R = cfg.ticks_per_step
        self._h = 1.0 / cfg.control_hz  # control period, s
        self._lo = np.asarray(cfg.workspace_lo, dtype=np.float64)
        self._hi = np.asarray(cfg.workspace_hi, dtype=np.float64)
        self._lock = threading.RLock()
        self._arrived = threading.Condition(self._lock)
        self._next_request_id = 0
        self._episode_first_id = 0
        self._episode = -1
        # driver watchdog and fault latch: kept across episodes (a fault outlives its episode)
        self._budget_s = cfg.driver_budget_ms / 1e3
        self._budgeted = {"read_state", "command"} | (set() if robot.is_simulated else {"advance"})
        self._call_s: dict[str, collections.deque] = {c: collections.deque(maxlen=1000) for c in DRIVER_CALLS}
        self._new_ms: dict[str, list[float]] = {c: [] for c in DRIVER_CALLS}
        self._over_by_call = {c: 0 for c in DRIVER_CALLS}
        self._tick_over: tuple[str, float] | None = None  # the slowest over-budget call of this tick
        self._over_streak = 0
        self._last_warn = -math.inf
        self._fault: DriverFault | None = None
        self._stop_cmds = False  # the stop after a fault still commands (the driver accepts commands)
        self._stopped = False  # the stop after a fault is complete
        self._init_episode_state(episode=0)

    # ------------------------------------------------------------------ episode
    def _init_episode_state(self, episode: int) -> None:
        cfg = self.cfg
        self._episode = int(episode)
        self._episode_first_id = self._next_request_id
        self._n = 0  # next tick to run
        self._prepared_step = -1  # step whose start-of-step work (observe/trigger) is done
        self._values: dict[int, np.ndarray] = {}  # committed action per integer step
        self._value_chunk: dict[int, int] = {}
        self._spans: list[_Span] = []
        self._ever_committed = False
        self._starving = False
        self._obs: collections.deque = collections.deque(maxlen=cfg.T_o)
        self._pending: dict[int, _Pending] = {}  # request id -> bookkeeping (bounded)
        self._in_flight: int = -1
        self._last_request_step: int | None = None
        self._retry = False  # the last request failed (invalid, lost, stale): ask again now
        self._inbox: list[_Arrival] = []
        self._deltas: collections.deque = collections.deque(maxlen=cfg.td_window)
        self._t_d = cfg.td_initial
        self._delta_last = -1
        self._hist = [0] * (cfg.usable + 2)
        self._counters = {k: 0 for k in _COUNTER_NAMES}
        self._boundaries: list[BoundaryRecord] = []
        self._log = _Log()
        self._requests_out: collections.deque = collections.deque(maxlen=cfg.keep_requests)
        self._goal: np.ndarray | None = None
        self._active_chunk = -1
        self._state: RobotState | None = None
        self._ee_acc = np.zeros(3)
        self._prev_meas_vel: np.ndarray | None = None
        self._cmd: np.ndarray | None = None  # last command (10,)
        self._follow_since: float | None = None  # clock time the following error went over its bound
        self._follow_max = 0.0
        self._cmd_v = np.zeros(3)
        self._cmd_a = np.zeros(3)
        self._spliced_this_tick = False
        self._last_committed_id = -1
        self._n_prev_cmd = -1  # tick of the previous command (-1: the start hold)
        self._t_prev_cmd = 0.0  # clock time of the previous command, s since the episode start
        self._resynced = False  # the loop skipped ticks before the next one (a stall)
        self._t_sent = 0.0  # realtime: when the previous command was handed to the driver
        self._p_sent: np.ndarray | None = None  # and its position

    def start_episode(self, episode: int) -> None:
        """Reset plan, statistics, counters and logs; restart the clock (step 0 = now).

        The command stream starts at rest at the robot's current pose (position clipped into the
        workspace). Answers to requests of earlier episodes are rejected as old. Raises
        :class:`DriverFaultError` while a fault is latched (see :meth:`clear_fault`), and latches
        one when the start state cannot be read or is not finite (nothing is commanded then).
        """
        if not isinstance(episode, (int, np.integer)) or episode < 0:
            raise ValueError(f"episode: must be an integer >= 0, got {episode!r}")
        with self._lock:
            if self._fault is not None:
                raise DriverFaultError(self._fault)
            self._init_episode_state(int(episode))
            st = self._call("read_state", self.robot.read_state)
            if st is not _FAILED and not _finite_state(st):
                self._latch("read_state", "nonfinite", f"read_state() returned a non-finite state at the start: {_describe(st)}")
            if self._fault is not None:
                self._stop_cmds = False
                self._stopped = True
                raise DriverFaultError(self._fault)
            cmd = self._initial_command(st)
            self._cmd = cmd
            self._state = st
            self.clock.start()
            self._t_prev_cmd = self._t_sent = self.clock.now()
            self._p_sent = cmd[0:3].copy()
            self._arrived.notify_all()

    def _initial_command(self, st: RobotState) -> np.ndarray:
        a = np.asarray(st.as_action(), dtype=np.float64).copy()
        if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
            raise ValueError("robot: read_state() returned a non-finite or wrongly shaped state")
        a[0:3] = np.clip(a[0:3], self._lo, self._hi)
        r6, ok = _orthonormal_rot6d(a[3:9])
        a[3:9] = r6 if ok else np.array([1.0, 0, 0, 0, 1.0, 0])
        a[9] = min(max(a[9], 0.0), 1.0)
        return a

    # ------------------------------------------------------------------ chunks in
    def submit_chunk(
        self,
        request_id: int,
        obs_step: int,
        actions: np.ndarray | None = None,
        trajectory: Trajectory | None = None,
        goal: np.ndarray | None = None,
        meta: dict | None = None,
    ) -> str:
        """Hand in the answer to a request (any thread). Never raises on bad data.

        ``actions`` (T_p, 10) for steps obs_step..obs_step+T_p-1 and/or a refined
        ``trajectory`` (10-D, absolute step time); when a trajectory is given it is what the robot
        follows. Returns ``"queued"`` (δ and staleness are decided on the control thread, see
        :attr:`boundaries`) or the rejection: ``"invalid"``, ``"unknown"``, ``"old"``,
        ``"duplicate"``.
        """
        cfg = self.cfg
        with self._lock:
            self._counters["chunks_received"] += 1
            try:
                rid = int(request_id)
                t = int(obs_step)
            except (TypeError, ValueError, OverflowError):
                self._counters["rejected_invalid"] += 1
                return "invalid"
            if rid < self._episode_first_id:
                self._counters["rejected_old"] += 1
                return "old"
            p = self._pending.get(rid)
            if p is None:
                # an id we issued but have forgotten is old; anything else was never issued
                key = "rejected_old" if rid < self._next_request_id else "rejected_unknown"
                self._counters[key] += 1
                return key.split("_")[1]
            if p.answered:
                self._counters["rejected_duplicate"] += 1
                return "duplicate"
            if rid < self._last_committed_id:
                # a newer chunk already drives the robot: never go back to an older plan
                p.answered = True
                self._counters["rejected_old"] += 1
                return "old"
            if t != p.request.obs_step:
                p.answered = True
                self._finish_request(rid)
                self._counters["rejected_invalid"] += 1
                self._arrived.notify_all()
                return "invalid"
            ok = True
            acts = None
            if actions is not None:
                try:
                    acts = np.array(actions, dtype=np.float64)
                except (TypeError, ValueError):
                    ok = False
                else:
                    ok = (
                        acts.shape == (cfg.T_p, ACTION_DIM)
                        and bool(np.all(np.isfinite(acts)))
                        and float(np.max(np.abs(acts))) <= cfg.action_abs_max
                    )
            if trajectory is not None:
                ok = ok and isinstance(trajectory, Trajectory) and trajectory.dim == ACTION_DIM
                if ok and not self._within_horizon(trajectory, t):
                    # a well-formed trajectory far from the chunk's steps: never evaluated or
                    # spliced (the step ranges it would span are unbounded)
                    p.answered = True
                    self._finish_request(rid)
                    self._counters["rejected_horizon"] += 1
                    self._arrived.notify_all()
                    return "invalid"
                if ok:
                    # the same sanity bound as plain actions, on its values at the chunk's steps
                    vals = trajectory.evaluate(np.arange(t, t + cfg.T_p, dtype=np.float64))
                    ok = bool(np.all(np.isfinite(vals))) and float(np.max(np.abs(vals))) <= cfg.action_abs_max
            if actions is None and trajectory is None:
                ok = False
            g = np.full(3, np.nan)  # no goal given (e.g. a policy without a goal head)
            if ok and goal is not None:
                try:
                    g = np.array(goal, dtype=np.float64)
                except (TypeError, ValueError):
                    ok = False
                else:
                    ok = g.shape == (3,) and bool(np.all(np.isfinite(g)))
            if not ok:
                # the request is answered (badly): stop waiting for it, a new one will be made
                p.answered = True
                self._finish_request(rid)
                self._counters["rejected_invalid"] += 1
                self._arrived.notify_all()
                return "invalid"
            p.answered = True
            self._inbox.append(
                _Arrival(rid, t, acts, trajectory, g, dict(meta) if isinstance(meta, dict) else {},
                         self._step_time_now_locked())
            )
            self._arrived.notify_all()
            return "queued"

    def _within_horizon(self, traj: Trajectory, obs_step: int) -> bool:
        """A chunk's trajectory starts within its own steps (obs_step - 1 .. obs_step + T_p) and
        lasts at most ``4 T_p`` steps: the refiner's start at the splice step and its length."""
        T_p = self.cfg.T_p
        t0, t_end = float(traj.t0), float(traj.t_end)
        return (math.isfinite(t0) and math.isfinite(t_end) and obs_step - 1 <= t0 <= obs_step + T_p
                and t_end <= t0 + 4 * T_p)

    def stream_position(self) -> "StreamPosition":
        """Where the executor's stream is, for the chunk filter in front of :meth:`submit_chunk`."""
        with self._lock:
            return StreamPosition(self._episode, self._n // self._R, self._next_request_id - 1, time.monotonic_ns())

    def _step_time_now_locked(self) -> float:
        if self.cfg.mode == "stepped":
            return self._n / self._R
        return self.clock.step_time()

    def _finish_request(self, rid: int) -> None:
        """The request ended without a usable chunk: ask again at the next step start."""
        if self._in_flight == rid:
            self._in_flight = -1
        self._retry = True

    # ------------------------------------------------------------------ stepped-mode waiting
    def waiting_for_chunk(self) -> bool:
        """True when the next tick cannot run until the pending chunk arrives (stepped mode)."""
        with self._lock:
            return self._waiting_locked(self._n)

    def _waiting_locked(self, n: int) -> bool:
        if self.cfg.mode != "stepped":
            return False
        step = n // self._R
        rid = self._in_flight
        if rid < 0:
            # the start-of-step work may still make a request that must be waited for at once
            return False
        p = self._pending[rid]
        if p.answered:
            return False
        return p.request.obs_step + self.cfg.stepped_delay <= step

    def wait_for_chunk(self, timeout: float | None = None) -> bool:
        """Block until the loop is no longer waiting (or timeout); True if it may proceed."""
        with self._arrived:
            return self._arrived.wait_for(lambda: not self._waiting_locked(self._n), timeout=timeout)

    def abandon_pending(self) -> int:
        """Give up on the request in flight (e.g. the server timed out); returns its id or -1."""
        with self._lock:
            rid = self._in_flight
            if rid >= 0:
                self._pending[rid].abandoned = True
                self._finish_request(rid)
                self._counters["requests_lost"] += 1
                self._arrived.notify_all()
            return rid

    # ------------------------------------------------------------------ the tick
    def tick(self) -> TickResult:
        """Run one control tick (does not wait for its due time; :meth:`run` does).

        With a fault latched, the tick is a stop tick (see :meth:`_tick_stop`): from the command
        stream alone, never from the plan or a measurement."""
        with self._lock:
            if self._cmd is None:
                raise RuntimeError("start_episode() must be called before tick()")
            self._tick_over = None
            result = self._tick_plan() if self._fault is None else None
            if self._fault is not None:  # latched before this tick, or by observe/read_state in it
                result = self._tick_stop()
        if result.advanced:
            if self.cfg.mode == "realtime":
                # the command leaves now: the next one is limited over the time since this instant,
                # so a delay between computing and sending (preemption) cannot shorten the next
                # interval as the driver sees it
                with self._lock:
                    t_send = self.clock.now()
                    dt_true = t_send - self._t_sent
                    if self._p_sent is not None and dt_true > 0 and t_send > self._t_prev_cmd:
                        # the interval the driver saw was longer than the one the limits used:
                        # the command stream's velocity is what it moved over that interval
                        v_prev = self._cmd_v - self._cmd_a * (self._t_prev_cmd - self._t_sent)
                        self._cmd_v = (result.command[0:3] - self._p_sent) / dt_true
                        self._cmd_a = (self._cmd_v - v_prev) / dt_true
                    self._t_prev_cmd = self._t_sent = t_send
                    self._p_sent = result.command[0:3].copy()
                    self._log.t[-1] = t_send
            if self._call("command", self.robot.command, result.command) is not _FAILED:
                self._call("advance", self.robot.advance)
        with self._lock:
            self._watchdog_tick()
            if self._fault is not None and not self._stopped and not np.any(self._cmd_v):
                self._stopped = True  # at rest: the last command sent is the hold
                log.warning("episode %d: stopped after the driver fault (%s)", self._episode, self._fault.reason)
            faulted = self._fault is not None
        if result.request is not None and self.on_request is not None and not faulted:
            self.on_request(result.request)
        return result

    def _tick_plan(self) -> TickResult | None:
        """A normal tick up to the command (None: a driver fault was latched on the way)."""
        with self._lock:
            n = self._n
            R = self._R
            if self.cfg.mode == "stepped":
                self.clock.wait_tick(n)  # stepped time is the tick count; never sleeps
            step, sub = divmod(n, R)
            tau = n / R
            request = None
            # start-of-step work runs on the first tick of each step (tick sub == 0 unless the
            # realtime loop skipped ticks to catch up)
            if self._prepared_step != step:
                self._prepared_step = step
                obs = self._call("observe", self.robot.observe)
                if obs is _FAILED:
                    return None
                self._obs.append((step, obs))
                self._check_lost(step)
                self._apply_arrivals(step, tau)
                request = self._maybe_request(step)
                self._prune(step)
            else:
                self._apply_arrivals(step, tau)
            if self._waiting_locked(n):
                self._counters["wait_polls"] += 1
                return TickResult(False, n, tau, request, None)
            return self._tick_command(n, step, tau, request)

    def _tick_command(self, n: int, step: int, tau: float, request: Request | None) -> TickResult | None:
        with self._lock:  # re-entrant; held by tick()
            st = self._call("read_state", self.robot.read_state)
            if st is _FAILED:
                return None
            if not _finite_state(st):
                # never command from it: the stop runs from the command stream alone
                self._latch("read_state", "nonfinite", f"read_state() returned a non-finite state: {_describe(st)}")
                return None
            if self._following_error(st):
                return None
            self._state = st
            self._update_meas_acc(st)
            flags = 0
            if self.cfg.mode == "realtime":
                # the command's time: the limits hold over the real time since the previous one
                t_cmd = self.clock.now()
                dt = max(t_cmd - self._t_prev_cmd, _MIN_DT)
                late = t_cmd - self.clock.tick_time(n)
                if self._resynced or late > self._h:
                    flags |= FLAG_LATE
                    if not self._resynced:
                        self._counters["late_ticks"] += 1
                self._resynced = False
            else:
                t_cmd = self.clock.now()
                dt = self._h
            if self._spliced_this_tick:
                flags |= FLAG_SPLICE
                self._spliced_this_tick = False
            cmd, f2, chunk = self._command_at(tau, n, dt)
            self._n_prev_cmd = n
            self._t_prev_cmd = t_cmd
            flags |= f2
            if flags & _CLAMP_MASK:
                self._counters["clamps"] += 1
            self._active_chunk = chunk
            self._log.t.append(t_cmd)
            self._log.tau.append(tau)
            self._log.step.append(step)
            self._log.cmd.append(cmd)
            self._log.ee_pos.append(np.array(st.ee_pos, dtype=np.float64))
            self._log.chunk.append(chunk)
            self._log.flags.append(flags)
            self._counters["ticks"] += 1
            self._n = n + 1
        return TickResult(True, n, tau, request, cmd.copy())

    def run(
        self,
        n_ticks: int | None = None,
        stop: threading.Event | None = None,
        wait_timeout: float = 0.05,
    ) -> int:
        """Run the loop for ``n_ticks`` ticks (or until ``stop`` is set); returns ticks run.

        Realtime: each tick waits for its due time (hybrid sleep). A loop that is more than one
        period behind (a stall) never replays the missed ticks: it resynchronises to the tick due
        now and follows the plan from there. Two commands are never less than half a period
        apart, and every command is limited over the real time since the previous one
        (``|Δp| <= v_max·Δt``, ``|Δv| <= a_max·Δt``), so a late loop cannot send a burst. With
        ``rt_priority > 0`` the
        calling thread runs under SCHED_FIFO for the duration of the call (where permitted; see
        :attr:`sched_fifo`). Stepped: never sleeps; while waiting for a chunk it blocks on
        :meth:`wait_for_chunk` in ``wait_timeout`` slices so ``stop`` is honoured.

        After a driver fault the ticks are stop ticks; the call returns early once the stop is
        complete (:attr:`stopped`), whatever ``n_ticks`` says.
        """
        done = 0
        fifo = False
        if self.cfg.mode == "realtime" and self.cfg.rt_priority > 0:
            fifo = set_thread_realtime_priority(self.cfg.rt_priority)
        self.sched_fifo = fifo
        try:
            while (n_ticks is None or done < n_ticks) and not (stop is not None and stop.is_set()):
                if self._fault is not None and self._stopped:
                    break  # latched and at rest: nothing more to run until the fault is cleared
                if self.cfg.mode == "realtime":
                    self.clock.wait_until(self._resync_if_behind())
                res = self.tick()
                if res.advanced:
                    done += 1
                else:
                    self.wait_for_chunk(timeout=wait_timeout)
        finally:
            if fifo:
                reset_thread_priority()
        return done

    #: whether the last :meth:`run` ran under SCHED_FIFO
    sched_fifo: bool = False

    def _resync_if_behind(self) -> float:
        """Catch-up rule; returns when the next tick may run (s since the episode start).

        A tick may run at its due time, and no sooner than half a period after the previous
        command. A next tick that is overdue by a period or more at that time is skipped, with
        every tick missed since, to the tick due then: missed ticks are never replayed. The first
        tick run in a step does that step's start work (observation, trigger) even when the
        step's first ticks were skipped."""
        with self._lock:
            earliest = max(self.clock.now(), self._t_prev_cmd + 0.5 * self._h)
            now_tick = int(math.floor(earliest / self._h))
            behind = now_tick - self._n
            if behind > 0:
                self._counters["skipped_ticks"] += behind
                self._counters["late_ticks"] += 1  # one stall
                self._resynced = True
                self._n = now_tick
            return max(self.clock.tick_time(self._n), self._t_prev_cmd + 0.5 * self._h)

    # ------------------------------------------------------------------ driver calls, watchdog, faults
    def _call(self, name: str, fn, *args):
        """Call the driver, timed; an exception latches a fault and returns ``_FAILED``."""
        t0 = self.clock.monotonic()
        try:
            out = fn(*args)
        except Exception as exc:  # any driver error: stop safely, never crash the loop
            self._record(name, self.clock.monotonic() - t0)
            with self._lock:
                if self._fault is None:
                    self._latch(name, "raised", f"{name}() raised {type(exc).__name__}: {exc}")
                else:
                    log.error("episode %d: %s() raised %s during the stop: %s", self._episode, name,
                              type(exc).__name__, exc)
                if name in ("command", "advance"):
                    # the driver no longer takes commands: what it last accepted is the hold
                    self._stop_cmds = False
                    self._stopped = True
            return _FAILED
        self._record(name, self.clock.monotonic() - t0)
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
                now = self.clock.monotonic()
                if now - self._last_warn >= 1.0:
                    self._last_warn = now
                    log.warning("driver watchdog: %s() took %.1f ms, over the %.1f ms budget (%d calls over it so far; "
                                "policy %s)", name, ms, self.cfg.driver_budget_ms, sum(self._over_by_call.values()),
                                self.cfg.watchdog_policy)

    def _watchdog_tick(self) -> None:
        over = self._tick_over
        self._over_streak = self._over_streak + 1 if over is not None else 0
        cfg = self.cfg
        if (over is not None and self._fault is None and cfg.watchdog_policy == "abort" and cfg.mode == "realtime"
                and self._over_streak >= cfg.watchdog_abort_after):
            self._latch(over[0], "over_budget",
                        f"watchdog: {over[0]}() took {over[1]:.1f} ms, over the {cfg.driver_budget_ms:g} ms budget, on "
                        f"{self._over_streak} consecutive ticks")

    def _following_error(self, st: RobotState) -> bool:
        """The servo controller's following-error check: True (and latched) once the measured end
        effector has been more than ``following_error_m`` from the last command for
        ``following_error_s``. Whatever the chunks say: a robot that does not go where it is
        told (a collision, a forged command it cannot follow, a driver that lost its servo) is
        stopped from the command stream, like any driver fault."""
        cfg = self.cfg
        err = float(np.linalg.norm(np.asarray(st.ee_pos, dtype=np.float64) - self._cmd[0:3]))
        if err <= cfg.following_error_m:
            self._follow_since = None
            return False
        now = self.clock.now()
        if self._follow_since is None:
            self._follow_since = now
        self._follow_max = max(self._follow_max, err)
        if now - self._follow_since < cfg.following_error_s:
            return False
        self._counters["following_error_stops"] += 1
        self._latch("following", "following_error",
                    f"following error: the end effector was {err:.3f} m from the command (up to {self._follow_max:.3f} m), "
                    f"over the {cfg.following_error_m:g} m bound for {now - self._follow_since:.2f} s")
        return True

    def _latch(self, call: str, kind: str, reason: str) -> None:
        """Latch a fault: drop the plan, stop using measurements, start the stop."""
        if self._fault is not None:
            return
        self._fault = DriverFault(call=call, kind=kind, reason=reason, episode=self._episode, tick=self._n,
                                  step_time=self._n / self._R)
        self._counters["driver_faults"] += 1
        log.error("episode %d tick %d: driver fault, stopping: %s", self._episode, self._n, reason)
        self._values.clear()
        self._value_chunk.clear()
        self._spans = []
        self._inbox = []
        self._requests_out.clear()
        if self._in_flight >= 0:
            self._pending[self._in_flight].abandoned = True
            self._in_flight = -1
        # a driver whose state cannot be read still takes commands: brake within the limits;
        # one whose command() raised does not: the last command it accepted is the hold
        self._stop_cmds = not (kind == "raised" and call in ("command", "advance"))
        self._stopped = self._cmd is None or not self._stop_cmds
        self._arrived.notify_all()

    def _tick_stop(self) -> TickResult:
        """One tick of the stop after a fault: brake to rest within the limits, from the command
        stream alone (no plan, no measurement); nothing once at rest or when commands fail."""
        n = self._n
        tau = n / self._R
        if self._stopped or not self._stop_cmds:
            self._stopped = True
            return TickResult(False, n, tau, None, None)
        t_cmd = self.clock.now()
        dt = max(t_cmd - self._t_prev_cmd, _MIN_DT) if self.cfg.mode == "realtime" else self._h
        v0 = self._cmd_v
        p, v, _ = self._limit(self._cmd[0:3], v0, None, None, dt)
        cmd = self._cmd.copy()
        cmd[0:3] = p
        self._cmd_a = (v - v0) / dt
        self._cmd_v = v
        self._cmd = cmd
        self._n_prev_cmd = n
        self._t_prev_cmd = t_cmd
        self._active_chunk = -1
        last = self._state.ee_pos if self._state is not None else cmd[0:3]
        lg = self._log
        lg.t.append(t_cmd)
        lg.tau.append(tau)
        lg.step.append(n // self._R)
        lg.cmd.append(cmd)
        lg.ee_pos.append(np.array(last, dtype=np.float64))  # the last finite measurement
        lg.chunk.append(-1)
        lg.flags.append(FLAG_FAULT)
        self._counters["ticks"] += 1
        self._n = n + 1
        return TickResult(True, n, tau, None, cmd.copy())

    def report_fault(self, call: str, kind: str, reason: str) -> None:
        """Latch a fault found outside the tick (the shell's episode API: ``reset``, ``done``).

        A failed ``reset`` leaves nothing to brake (no command is sent); any other call is
        followed by the stop, as for a fault inside a tick."""
        with self._lock:
            self._latch(call, kind, reason)
            if call == "reset":
                self._stop_cmds = False
                self._stopped = True

    @property
    def fault(self) -> DriverFault | None:
        """The latched driver fault, or None."""
        with self._lock:
            return self._fault

    @property
    def stopped(self) -> bool:
        """True once the stop after a latched fault is complete (the robot is commanded at rest)."""
        with self._lock:
            return self._fault is not None and self._stopped

    def clear_fault(self) -> DriverFault | None:
        """Clear a latched fault (an operator's decision); returns it, or None if none was latched.

        Only once the stop is complete; the next :meth:`start_episode` may run after this."""
        with self._lock:
            f = self._fault
            if f is None:
                return None
            if not self._stopped:
                raise RuntimeError("clear_fault: the stop after the fault is still running")
            self._fault = None
            self._stopped = False
            self._stop_cmds = False
            self._over_streak = 0
            log.warning("driver fault cleared: %s", f.reason)
            return f

    def driver_timing(self) -> dict[str, dict[str, float]]:
        """Per driver call over its last 1000 calls: ``n``, ``p50_ms``, ``p99_ms``, ``max_ms``, and
        ``over_budget`` (calls over the budget since the executor was made)."""
        with self._lock:
            out = {}
            for c, d in self._call_s.items():
                a = np.asarray(d, dtype=np.float64) * 1e3
                p50, p99 = (np.percentile(a, [50, 99]) if a.size else (0.0, 0.0))
                out[c] = {"n": float(a.size), "p50_ms": float(p50), "p99_ms": float(p99),
                          "max_ms": float(a.max()) if a.size else 0.0, "over_budget": float(self._over_by_call[c])}
            return out

    def pop_driver_samples(self) -> dict[str, list[float]]:
        """Durations (ms) of the driver calls since the last call, per call (for telemetry)."""
        with self._lock:
            out = {c: v for c, v in self._new_ms.items() if v}
            self._new_ms = {c: [] for c in DRIVER_CALLS}
            return out

    # ------------------------------------------------------------------ requests
    def _check_lost(self, step: int) -> None:
        rid = self._in_flight
        if rid >= 0:
            p = self._pending[rid]
            if not p.answered and step > p.request.deadline_step:
                p.abandoned = True
                self._finish_request(rid)
                self._counters["requests_lost"] += 1

    def _maybe_request(self, step: int) -> Request | None:
        if self._in_flight >= 0:
            return None
        cfg = self.cfg
        if self._last_request_step is not None and not self._retry:
            if step < self._last_request_step + (cfg.T_a - self._t_d):
                return None
        rid = self._next_request_id
        self._next_request_id += 1
        obs, images = self._observation_window(step)
        s = cfg.forced_shift
        cond = self._committed_slice(step + s, cfg.T_f)
        req = Request(
            request_id=rid,
            episode=self._episode,
            obs_step=step,
            observations=obs,
            images=images,
            future_actions=None if cond is None else cond.astype(np.float32),
            deadline_step=step + cfg.usable,
            effect_step=step + cfg.stepped_delay if cfg.mode == "stepped" else None,
        )
        if req.effect_step is not None:
            req = dataclasses.replace(req, effect_pva=self._pva_at(req.effect_step))
        aligned = cond if s == 0 else self._committed_slice(step, cfg.T_f)
        self._pending[rid] = _Pending(req, cond, aligned)
        while len(self._pending) > cfg.keep_requests:
            oldest = min(self._pending)
            if oldest == rid:
                break
            del self._pending[oldest]
        self._in_flight = rid
        self._last_request_step = step
        self._retry = False
        self._counters["requests"] += 1
        self._requests_out.append(req)
        return req

    def _observation_window(self, step: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        T_o = self.cfg.T_o
        hist = list(self._obs)
        picked: list[Observation] = []
        for j in range(T_o):
            want = step - T_o + 1 + j
            cand = [o for (k, o) in hist if k <= want]
            # before the episode's first observation: repeat the first one
            picked.append(cand[-1] if cand else hist[0][1])
        lows = np.stack([np.asarray(o.lowdim, dtype=np.float32).reshape(-1) for o in picked])
        cams = set(picked[0].images)
        for o in picked[1:]:
            cams &= set(o.images)
        images = {c: np.stack([np.asarray(o.images[c], dtype=np.uint8) for o in picked]) for c in sorted(cams)}
        return lows, images

    def pop_requests(self) -> list[Request]:
        """Requests made since the last call (oldest first), for a server to publish."""
        with self._lock:
            out = list(self._requests_out)
            self._requests_out.clear()
            return out

    def _pva_at(self, step: int) -> np.ndarray:
        """(3, 10) value, velocity, acceleration in step time of the plan at ``step``: the active
        chunk's trajectory or committed actions (``plan_pva``, the rule ``ExecState`` applies),
        else the command stream (the hold before the first chunk)."""
        tr = next((sp.traj for sp in reversed(self._spans) if sp.chunk == self._active_chunk), None)
        pva = plan_pva(step, tr, self._values.get)
        if pva is not None:
            return pva
        if self._cmd is None:
            return np.zeros((3, ACTION_DIM))
        return command_pva(self._cmd, self._cmd[0:3], self._cmd_v, self._cmd_a, self._h * self._R)

    # ------------------------------------------------------------------ plan
    def _committed_slice(self, start: int, length: int) -> np.ndarray | None:
        rows = [self._values.get(k) for k in range(start, start + length)]
        if any(r is None for r in rows):
            return None
        return np.stack(rows).astype(np.float64)

    def _apply_arrivals(self, step: int, tau: float) -> None:
        if not self._inbox:
            return
        cfg = self.cfg
        keep: list[_Arrival] = []
        for arr in self._inbox:
            p = self._pending.get(arr.request_id)
            t = arr.obs_step
            if cfg.mode == "stepped" and p is not None and not p.abandoned:
                effect = t + cfg.stepped_delay
                if effect > step:
                    keep.append(arr)  # held until its step comes
                    continue
                # an answer that was late in stepped mode (e.g. after a lost request) takes
                # effect now
                effect = max(effect, int(math.ceil(tau - _EPS)))
            else:
                effect = int(math.ceil(tau - _EPS))
            self._commit(arr, effect, p)
        self._inbox = keep

    def _commit(self, arr: _Arrival, effect: int, p: _Pending | None) -> None:
        cfg = self.cfg
        t = arr.obs_step
        traj = arr.trajectory
        if traj is not None:
            effect = max(effect, int(math.ceil(traj.t0 - _EPS)))
        delta = effect - t
        if p is not None and self._in_flight == arr.request_id:
            self._in_flight = -1
        # every measured δ feeds the estimate, stale ones included (they are latency too)
        self._deltas.append(delta)
        self._delta_last = delta
        self._hist[min(max(delta, 0), len(self._hist) - 1)] += 1
        q = float(np.percentile(np.asarray(self._deltas, dtype=np.float64), cfg.td_percentile))
        self._t_d = int(min(max(math.ceil(q - _EPS), 0), cfg.T_a - 1))

        steps_new = np.arange(t, t + cfg.T_p)
        if traj is not None:
            last = min(int(math.floor(traj.t_end + _EPS)), t + cfg.T_p - 1)
            covered = np.arange(effect, last + 1)
            new_first = (
                arr.actions[: cfg.T_f].copy()
                if arr.actions is not None
                else traj.evaluate(steps_new[: cfg.T_f].astype(np.float64))
            )
        else:
            covered = np.arange(effect, t + cfg.T_p)
            new_first = arr.actions[: cfg.T_f].copy()
        stale = delta > cfg.usable or covered.size == 0
        # only one request is in flight, so the plan for steps t.. is what it was at request time
        committed_before = self._committed_slice(t, cfg.T_f)
        if committed_before is None and p is not None and p.aligned is not None:
            committed_before = p.aligned.copy()
        rec = BoundaryRecord(
            request_id=arr.request_id,
            obs_step=t,
            effect_step=effect,
            delta=delta,
            accepted=not stale,
            arrival_step_time=arr.arrival_step_time,
            committed=committed_before,
            condition=None if p is None or p.condition is None else p.condition.copy(),
            new=new_first,
            goal=arr.goal.copy(),
            refined=traj is not None,
            meta=arr.meta,
        )
        self._boundaries.append(rec)
        if stale:
            self._counters["chunks_stale"] += 1
            self._retry = True
            return
        self._last_committed_id = max(self._last_committed_id, arr.request_id)
        # splice: everything from the effect step on is replaced by the new chunk
        for k in [k for k in self._values if k >= effect]:
            del self._values[k]
            self._value_chunk.pop(k, None)
        spans = []
        for sp in self._spans:
            if sp.start >= effect:
                continue
            if sp.end > effect or (sp.closed and sp.end >= effect):
                sp = _Span(sp.start, float(effect), False, sp.traj, sp.chunk)
            spans.append(sp)
        if traj is not None:
            vals = traj.evaluate(covered.astype(np.float64))
            end = min(traj.t_end, float(t + cfg.T_p - 1))
            spans.append(_Span(float(effect), end, True, traj, arr.request_id))
        else:
            vals = arr.actions[effect - t :]
        for k, v in zip(covered.tolist(), vals):
            self._values[k] = np.array(v, dtype=np.float64)
            self._value_chunk[k] = arr.request_id
        self._spans = spans
        self._ever_committed = True
        self._goal = arr.goal.copy()
        self._counters["chunks_accepted"] += 1
        self._spliced_this_tick = True

    def _prune(self, step: int) -> None:
        # keep a couple of past steps: interpolation needs floor(τ), A^c needs >= t
        old = [k for k in self._values if k < step - 2]
        for k in old:
            del self._values[k]
            self._value_chunk.pop(k, None)
        self._spans = [sp for sp in self._spans if sp.end >= step - 2]

    def _plan_value(self, tau: float) -> tuple[np.ndarray | None, int]:
        for sp in reversed(self._spans):
            if sp.start - _EPS <= tau and (tau < sp.end or (sp.closed and tau <= sp.end + _EPS)):
                return sp.traj.evaluate(min(max(tau, sp.start), sp.end)), sp.chunk
        k = int(math.floor(tau + _EPS))
        f = tau - k
        a = self._values.get(k)
        if a is None:
            return None, -1
        if f <= _EPS:
            return a, self._value_chunk.get(k, -1)
        b = self._values.get(k + 1)
        if b is None:
            return None, -1
        return a + (b - a) * f, self._value_chunk.get(k, -1)

    def _plan_value_and_previous(self, tau: float, back: float | None = None):
        """(value at τ, chunk, value ``back`` earlier or None): one evaluation for a trajectory.

        ``back`` is in step time, one tick by default (the previous command's tick)."""
        step_h = 1.0 / self._R if back is None else back
        for sp in reversed(self._spans):
            if sp.start - _EPS <= tau and (tau < sp.end or (sp.closed and tau <= sp.end + _EPS)):
                t1 = min(max(tau, sp.start), sp.end)
                if tau - step_h >= sp.start - _EPS:
                    both = sp.traj.evaluate(np.array([max(tau - step_h, sp.start), t1]))
                    return both[1], sp.chunk, both[0]
                return sp.traj.evaluate(t1), sp.chunk, None
        v, c = self._plan_value(tau)
        return v, c, None

    def _plan_ahead(self, tau: float) -> bool:
        """True when a committed plan starts within the current step (not starvation)."""
        k = int(math.floor(tau + _EPS)) + 1
        return k in self._values or any(sp.start > tau for sp in self._spans)

    def plan_value(self, step_time: float) -> np.ndarray | None:
        """The committed plan (unclamped) at a step time, or None where nothing is committed."""
        with self._lock:
            v, _ = self._plan_value(float(step_time))
            return None if v is None else np.array(v, dtype=np.float64)

    # ------------------------------------------------------------------ command
    def _command_at(self, tau: float, n: int, dt: float) -> tuple[np.ndarray, int, int]:
        """The command for tick ``n`` (step time ``tau``), ``dt`` s after the previous command."""
        flags = 0
        prev = self._cmd
        p0 = prev[0:3]
        v0 = self._cmd_v
        k_back = n - self._n_prev_cmd if self._n_prev_cmd >= 0 else 1  # ticks since the last command
        back = None if k_back == 1 else k_back / self._R
        target, chunk, self._prev_value = self._plan_value_and_previous(tau, back)
        anchor = None
        if target is not None and not np.all(np.isfinite(target)):
            flags |= FLAG_NONFINITE
            target = None
        if target is None:
            if self._ever_committed and not self._plan_ahead(tau):
                flags |= FLAG_STARVING
                self._counters["starvation_ticks"] += 1
                if not self._starving:
                    self._starving = True
                    self._counters["starvation_events"] += 1
            else:
                flags |= FLAG_NO_PLAN
            chunk = -1
            p_des = None
            rot = prev[3:9]
            grip = prev[9]
        else:
            self._starving = False
            p_des = np.asarray(target[0:3], dtype=np.float64)
            clipped = np.clip(p_des, self._lo, self._hi)
            if np.any(clipped != p_des):
                flags |= FLAG_CLAMP_WORKSPACE
            p_des = clipped
            # where the plan was at the previous command's tick (its own motion since); ahead of
            # the plan's start, extrapolate back from its next tick
            step_h = 1.0 / self._R
            prv = self._prev_value
            if prv is None:
                prv, _ = self._plan_value(tau - (step_h if back is None else back))
            if prv is not None and np.all(np.isfinite(prv[0:3])):
                anchor = np.clip(prv[0:3], self._lo, self._hi)
            else:
                nxt, _ = self._plan_value(tau + step_h)
                if nxt is not None and np.all(np.isfinite(nxt[0:3])):
                    nxt_c = np.clip(nxt[0:3], self._lo, self._hi)
                    anchor = 2.0 * p_des - nxt_c if back is None else p_des + k_back * (p_des - nxt_c)
                else:
                    anchor = p_des
            rot, ok = _orthonormal_rot6d(target[3:9])
            if not ok:
                flags |= FLAG_ROT_FALLBACK
                rot = prev[3:9]
            grip = float(target[9])
            if not 0.0 <= grip <= 1.0:
                flags |= FLAG_CLAMP_GRIPPER
                grip = min(max(grip, 0.0), 1.0)
        p, v, f3 = self._limit(p0, v0, p_des, anchor, dt)
        flags |= f3
        cmd = np.empty(ACTION_DIM)
        cmd[0:3] = p
        cmd[3:9] = rot
        cmd[9] = grip
        if not np.all(np.isfinite(cmd)):  # belt and braces: never hand NaN to the robot
            flags |= FLAG_NONFINITE
            cmd = prev.copy()
            v = np.zeros(3)
        self._cmd_a = (v - v0) / dt
        self._cmd_v = v
        self._cmd = cmd
        return cmd, flags, chunk

    def _limit(
        self, p0: np.ndarray, v0: np.ndarray, p_des: np.ndarray | None, anchor: np.ndarray | None,
        dt: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Next commanded position under the per-axis limits; returns (p, v, flags).

        ``p_des`` is the plan now, ``anchor`` the plan at the previous command's tick, ``dt`` the
        time since the previous command (s; the control period on the stepped clock, the real
        time on the realtime clock). The command moves as p = p0 + v·dt. Tracking law: feed forward
        the plan's own motion (p_des - anchor) and close the previous error (p0 - anchor) no
        faster than a braking curve allows, so a command on the plan stays exactly on it and a
        jump is approached without overshoot. Hard bounds, per axis: |v - v0| <= a_max·dt,
        |v| <= v_max, and a braking envelope at each workspace face
        (v·dt + v²/(2·a_max) <= distance to the face), which keeps a stop inside the box always
        possible whatever the later periods are, so the box is never left and no face forces a
        deceleration above a_max. ``p_des`` None brakes to a hold.
        """
        # Scalar per-axis arithmetic: on 3-vectors plain floats are several times faster than numpy.
        cfg = self.cfg
        h = self._h if dt is None else dt
        a = cfg.a_max
        vm = cfg.v_max
        ah = a * h
        ah2 = ah * ah
        flags = 0
        p_out = [0.0, 0.0, 0.0]
        v_out = [0.0, 0.0, 0.0]
        for i in range(3):
            q0 = float(p0[i])
            w0 = float(v0[i])
            lo_i = float(self._lo[i])
            hi_i = float(self._hi[i])
            if p_des is None:
                v_want = 0.0
            else:
                anc = float(anchor[i])
                v_plan = min(max((float(p_des[i]) - anc) / h, -vm), vm)
                gap = anc - q0
                dist = abs(gap)
                corr = min(dist / h, -ah + math.sqrt(ah2 + 2.0 * a * dist))
                v_want = v_plan + (corr if gap >= 0.0 else -corr)
            brake_hi = -ah + math.sqrt(ah2 + 2.0 * a * max(hi_i - q0, 0.0))
            brake_lo = -ah + math.sqrt(ah2 + 2.0 * a * max(q0 - lo_i, 0.0))
            lo_b = max(w0 - ah, -vm, -brake_lo)
            hi_b = min(w0 + ah, vm, brake_hi)
            if lo_b > hi_b:  # only reachable from an infeasible start: favour the box
                lo_b, hi_b = -brake_lo, brake_hi
            v = min(max(v_want, lo_b), hi_b)
            if p_des is not None and abs(v - v_want) > 1e-12:
                on_acc = abs(v - (w0 - ah)) < 1e-12 or abs(v - (w0 + ah)) < 1e-12
                flags |= FLAG_CLAMP_ACC if on_acc else FLAG_CLAMP_VEL
            q = min(max(q0 + v * h, lo_i), hi_i)
            p_out[i] = q
            v_out[i] = (q - q0) / h
        return np.array(p_out), np.array(v_out), flags

    # ------------------------------------------------------------------ helpers
    def _update_meas_acc(self, st: RobotState) -> None:
        vel = np.asarray(st.ee_vel, dtype=np.float64)
        if not np.all(np.isfinite(vel)):
            return
        if self._prev_meas_vel is not None:
            raw = (vel - self._prev_meas_vel) / self._h
            self._ee_acc = 0.8 * self._ee_acc + 0.2 * raw  # low-pass: raw differences are noisy
        self._prev_meas_vel = vel.copy()

    # ------------------------------------------------------------------ outputs
    def state(self, horizon: int | None = None) -> ExecutorState:
        """A snapshot for ``exec/state``; ``committed`` holds up to ``horizon`` (T_p) steps."""
        cfg = self.cfg
        horizon = cfg.T_p if horizon is None else int(horizon)
        with self._lock:
            step = self._n // self._R
            rows = []
            for k in range(step, step + horizon):
                v = self._values.get(k)
                if v is None:
                    break
                rows.append(v)
            committed = np.stack(rows) if rows else np.zeros((0, ACTION_DIM))
            tr = None
            for sp in reversed(self._spans):
                if sp.chunk == self._active_chunk:
                    tr = sp.traj
                    break
            st = self._state
            if st is not None:
                ee_pos = np.array(st.ee_pos, dtype=np.float64)
                ee_vel = np.array(st.ee_vel, dtype=np.float64)
                grip = float(min(max(st.gripper, 0.0), 1.0)) if math.isfinite(st.gripper) else 0.0
            else:
                ee_pos, ee_vel, grip = np.zeros(3), np.zeros(3), 0.0
            cmd = self._cmd if self._cmd is not None else np.zeros(ACTION_DIM)
            return ExecutorState(
                episode=self._episode,
                step=step,
                step_time=self._n / self._R,
                ee_pos=ee_pos,
                ee_vel=ee_vel,
                ee_acc=self._ee_acc.copy(),
                gripper=grip,
                cmd_pos=cmd[0:3].copy(),
                cmd_vel=self._cmd_v.copy(),
                cmd_acc=self._cmd_a.copy(),
                committed_start_step=step,
                committed=committed,
                committed_traj=tr,
                active_chunk=self._active_chunk,
                delta_last=self._delta_last,
                t_d=self._t_d,
                delta_hist=list(self._hist),
                goal=None if self._goal is None else self._goal.copy(),
                waiting=self._waiting_locked(self._n),
                in_flight=self._in_flight,
                counters=dict(self._counters),
                last_request_id=self._next_request_id - 1,
                fault=self._fault,
            )

    @property
    def t_d(self) -> int:
        """Current estimate of the delay in steps."""
        with self._lock:
            return self._t_d

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    @property
    def boundaries(self) -> list[BoundaryRecord]:
        """Every chunk boundary of the episode (accepted and stale), in order."""
        with self._lock:
            return list(self._boundaries)

    @property
    def next_tick(self) -> int:
        with self._lock:
            return self._n

    def executed_log(self) -> dict[str, np.ndarray]:
        """The per-tick log of the episode as arrays.

        ``t`` (M,) s since episode start when the command was sent (measured in realtime, nominal in
        stepped), ``tau`` (M,)
        step time, ``step`` (M,) int, ``cmd`` (M, 10) the command sent, ``ee_pos`` (M, 3) the
        measured end-effector position at the tick (before the command), ``chunk`` (M,) int
        request id of the chunk that produced the command (-1: hold), ``flags`` (M,) int bit mask
        (see ``FLAG_NAMES``).
        """
        with self._lock:
            lg = self._log
            m = len(lg.t)
            return {
                "t": np.asarray(lg.t, dtype=np.float64),
                "tau": np.asarray(lg.tau, dtype=np.float64),
                "step": np.asarray(lg.step, dtype=np.int64),
                "cmd": np.stack(lg.cmd) if m else np.zeros((0, ACTION_DIM)),
                "ee_pos": np.stack(lg.ee_pos) if m else np.zeros((0, 3)),
                "chunk": np.asarray(lg.chunk, dtype=np.int64),
                "flags": np.asarray(lg.flags, dtype=np.int64),
            }


def _finite_state(st) -> bool:
    """A usable measurement: the RobotState fields with the right shapes, all finite."""
    try:
        pos = np.asarray(st.ee_pos, dtype=np.float64)
        r6 = np.asarray(st.ee_rot6d, dtype=np.float64)
        vel = np.asarray(st.ee_vel, dtype=np.float64)
        g = float(st.gripper)
    except (AttributeError, TypeError, ValueError):
        return False
    return (pos.shape == (3,) and r6.shape == (6,) and vel.shape == (3,) and bool(np.all(np.isfinite(pos)))
            and bool(np.all(np.isfinite(r6))) and bool(np.all(np.isfinite(vel))) and math.isfinite(g))


def _describe(st) -> str:
    try:
        return (f"ee_pos={np.asarray(st.ee_pos).tolist()} ee_vel={np.asarray(st.ee_vel).tolist()} "
                f"gripper={st.gripper!r}")[:200]
    except Exception:  # noqa: BLE001 - only for the message
        return repr(st)[:200]


def _orthonormal_rot6d(r6: np.ndarray) -> tuple[np.ndarray, bool]:
    """Gram-Schmidt a rot6d; (result, ok). Not ok for non-finite or (nearly) degenerate input.

    Same construction as ``common.geometry.rot6d_to_matrix`` (normalize the first column, remove
    its component from the second, normalize), written on floats because it runs every tick.
    """
    r6 = np.asarray(r6, dtype=np.float64)
    if r6.shape != (6,):
        return r6, False
    x0, x1, x2, y0, y1, y2 = (float(c) for c in r6)
    n1 = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if not (math.isfinite(n1) and n1 >= 1e-6) or not all(math.isfinite(c) for c in (y0, y1, y2)):
        return r6, False
    x0, x1, x2 = x0 / n1, x1 / n1, x2 / n1
    d = x0 * y0 + x1 * y1 + x2 * y2
    z0, z1, z2 = y0 - d * x0, y1 - d * x1, y2 - d * x2
    n2 = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    if n2 < 1e-6 * max(1.0, math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)):
        return r6, False
    return np.array([x0, x1, x2, z0 / n2, z1 / n2, z2 / n2]), True
