"""The executor's values: tick flags, counters, and what goes in and out (requests, boundary
records, the state snapshot, driver faults). Plain data, shared by the executor's parts
(``common/execution.py`` re-exports all of it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from common.messages import NO_REQUEST
from common.trajectory import Trajectory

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
FLAG_CLAMP_ROT = 1 << 11  # the orientation's rate limit cut the turn
FLAG_CLAMP_TILT = 1 << 12  # the target's tool axis lay outside the tilt cone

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
    FLAG_CLAMP_ROT: "clamp_rot",
    FLAG_CLAMP_TILT: "clamp_tilt",
}
#: the flags that count a tick as clamped
CLAMP_MASK = (
    FLAG_CLAMP_WORKSPACE
    | FLAG_CLAMP_VEL
    | FLAG_CLAMP_ACC
    | FLAG_CLAMP_GRIPPER
    | FLAG_ROT_FALLBACK
    | FLAG_NONFINITE
    | FLAG_CLAMP_ROT
    | FLAG_CLAMP_TILT
)

EPS = 1e-9  # step-time tolerance
MIN_DT = 1e-6  # s: the shortest interval the limits are computed over (two commands at one instant)

#: the episode's counters, in the order ``ExecutorState.counters`` lists them
COUNTER_NAMES = (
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
    #: the step the answer takes effect at: exactly on the stepped clock (t + d); on the realtime
    #: clock the expected one (t + T_d, ``predict_effect``): an answer that arrives sooner waits
    #: for it, a later one takes effect on arrival. None: not announced
    effect_step: int | None = None
    #: with ``effect_step``: (3, 10) value, velocity, acceleration of the plan there (step time)
    effect_pva: np.ndarray | None = None
    #: realtime clock: the wall time (ms) from the request within which its answer must arrive
    #: so that neither it (the plan in force runs out) nor the next answer (asked on arrival,
    #: as slow as T_d + 1) starves; with nothing committed, before it would be stale. None on the
    #: stepped clock (the world waits for the answer)
    budget_ms: float | None = None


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
    #: steps the answer's actions were shifted later (first_answer_waits); its latency in steps
    #: is delta + held
    held: int = 0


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
    last_request_id: int = NO_REQUEST  # the newest request id issued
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
