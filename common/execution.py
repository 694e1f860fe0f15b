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

The executor is made of parts, each with one responsibility (``docs/ARCHITECTURE.md``):
``exec_config`` (:class:`ExecutorConfig`), ``exec_types`` (flags, counters, the I/O values),
``exec_requests`` (when to ask, T_d, the requests made), ``exec_intake`` (the checks on an
answer, its effect step), ``exec_plan`` (the committed plan and the splice), ``exec_command``
(the command and its limits), ``exec_driver`` (driver calls, watchdog, fault latch),
``exec_log`` (the tick log and boundaries) and ``exec_loop`` (the tick over those parts, and
its pacing). :class:`Executor` is their public, thread-safe face under one lock; everything
public is importable from here.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from common.clock import StepClock, make_clock, reset_thread_priority, set_thread_realtime_priority
from common.exec_config import ExecutorConfig
from common.exec_intake import Arrival, check_chunk
from common.exec_loop import ControlLoop
from common.exec_requests import RequestSchedule
from common.exec_types import (
    COUNTER_NAMES,
    DRIVER_CALLS,
    FLAG_CLAMP_ACC,
    FLAG_CLAMP_GRIPPER,
    FLAG_CLAMP_ROT,
    FLAG_CLAMP_VEL,
    FLAG_CLAMP_WORKSPACE,
    FLAG_FAULT,
    FLAG_LATE,
    FLAG_NAMES,
    FLAG_NO_PLAN,
    FLAG_NONFINITE,
    FLAG_ROT_FALLBACK,
    FLAG_SPLICE,
    FLAG_STARVING,
    BoundaryRecord,
    DriverFault,
    DriverFaultError,
    ExecutorState,
    Request,
    StreamPosition,
    TickResult,
)
from common.robot import ACTION_DIM, Robot

__all__ = [
    "ExecutorConfig",
    "Request",
    "ExecutorState",
    "BoundaryRecord",
    "TickResult",
    "Executor",
    "FLAG_NAMES",
    "FLAG_CLAMP_WORKSPACE",
    "FLAG_CLAMP_ROT",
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


class Executor:
    """Drives a :class:`Robot` from committed chunks; see the module docstring.

    The public, thread-safe face over the parts: the request schedule and the control loop
    (which holds the per-episode plan, command stream and log, and the driver guard). One
    re-entrant lock, made here, covers them all; every method takes it for its call, and the
    control loop releases it only around the ``command``/``advance`` driver calls."""

    #: whether the last :meth:`run` ran under SCHED_FIFO
    sched_fifo: bool = False

    def __init__(
        self,
        robot: Robot,
        config: ExecutorConfig | None = None,
        clock: StepClock | None = None,
        on_request: Callable[[Request], None] | None = None,
    ) -> None:
        if not isinstance(robot, Robot):
            raise ValueError(f"robot: expected a common.robot.Robot, got {type(robot).__name__}")
        self.cfg = cfg = config or ExecutorConfig()
        if clock is None:
            kw = {"spin_s": cfg.spin_s} if cfg.mode == "realtime" else {}
            clock = make_clock(cfg.mode, cfg.dt, cfg.control_hz, **kw)
        if clock.mode != cfg.mode:
            raise ValueError(f"clock: a {clock.mode!r} clock for a {cfg.mode!r} executor")
        if clock.ticks_per_step != cfg.ticks_per_step or abs(clock.dt - cfg.dt) > 1e-12:
            raise ValueError("clock: dt/control_hz differ from the executor config")
        self.robot = robot
        self.clock = clock
        self.on_request = on_request
        self._R = cfg.ticks_per_step
        self._lock = threading.RLock()
        self._arrived = threading.Condition(self._lock)
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)  # the episode's, shared by the parts
        self._requests = RequestSchedule(cfg, self._counters)
        self._loop = ControlLoop(cfg, robot, clock, self._lock, self._arrived, self._counters, self._requests)
        self._guard = self._loop.guard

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
            if self._guard.fault is not None:
                raise DriverFaultError(self._guard.fault)
            self._loop.start(int(episode))

    def submit_chunk(
        self,
        request_id: int,
        obs_step: int,
        actions: np.ndarray | None = None,
        trajectory=None,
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
        with self._lock:
            self._counters["chunks_received"] += 1
            p = self._requests.admit(request_id, obs_step, self._loop.plan.newest)
            if isinstance(p, str):
                if p == "invalid":
                    self._arrived.notify_all()
                return p
            q = p.request
            reason, acts, g = check_chunk(self.cfg, q.obs_step, actions, trajectory, goal)
            if reason is not None:
                self._requests.fail(q.request_id)  # answered badly: a new request will be made
                self._counters[reason] += 1
                self._arrived.notify_all()
                return "invalid"
            p.answered = True
            self._loop.inbox.append(
                Arrival(
                    q.request_id,
                    q.obs_step,
                    acts,
                    trajectory,
                    g,
                    dict(meta) if isinstance(meta, dict) else {},
                    self._loop.step_time_now(),
                )
            )
            self._arrived.notify_all()
            return "queued"

    def tick(self) -> TickResult:
        """Run one control tick (does not wait for its due time; :meth:`run` does).

        With a fault latched, the tick is a stop tick: from the command stream alone, never from
        the plan or a measurement."""
        return self._loop.tick(self.on_request)

    def run(self, n_ticks: int | None = None, stop: threading.Event | None = None, wait_timeout: float = 0.05) -> int:
        """Run the loop for ``n_ticks`` ticks (or until ``stop`` is set); returns ticks run.

        Realtime: each tick waits for its due time (hybrid sleep). A loop that is more than one
        period behind (a stall) never replays the missed ticks: it resynchronises to the tick due
        now and follows the plan from there. Two commands are never less than half a period
        apart, and every command is limited over the real time since the previous one
        (``|Δp| <= v_max·Δt``, ``|Δv| <= a_max·Δt``), so a late loop cannot send a burst. With
        ``rt_priority > 0`` the calling thread runs under SCHED_FIFO for the duration of the call
        (where permitted; see :attr:`sched_fifo`). Stepped: never sleeps; while waiting for a
        chunk it blocks on :meth:`wait_for_chunk` in ``wait_timeout`` slices so ``stop`` is
        honoured.

        After a driver fault the ticks are stop ticks; the call returns early once the stop is
        complete (:attr:`stopped`), whatever ``n_ticks`` says.
        """
        cfg = self.cfg
        fifo = (
            set_thread_realtime_priority(cfg.rt_priority) if cfg.mode == "realtime" and cfg.rt_priority > 0 else False
        )
        self.sched_fifo = fifo
        try:
            return self._loop.run(self.tick, n_ticks, stop, wait_timeout)
        finally:
            if fifo:
                reset_thread_priority()

    # ------------------------------------------------------------------ faults
    def report_fault(self, call: str, kind: str, reason: str) -> None:
        """Latch a fault found outside the tick (the shell's episode API: ``reset``, ``done``).

        A failed ``reset`` leaves nothing to brake (no command is sent); any other call is
        followed by the stop, as for a fault inside a tick."""
        with self._lock:
            self._loop.latch(call, kind, reason)
            if call == "reset":
                self._guard.end_stop()

    @property
    def fault(self) -> DriverFault | None:
        """The latched driver fault, or None."""
        with self._lock:
            return self._guard.fault

    @property
    def stopped(self) -> bool:
        """True once the stop after a latched fault is complete (the robot is commanded at rest)."""
        with self._lock:
            return self._guard.fault is not None and self._guard.stopped

    def clear_fault(self) -> DriverFault | None:
        """Clear a latched fault (an operator's decision); returns it, or None if none was latched.

        Only once the stop is complete; the next :meth:`start_episode` may run after this."""
        with self._lock:
            return self._guard.clear()

    def driver_timing(self) -> dict[str, dict[str, float]]:
        """Per driver call over its last 1000 calls: ``n``, ``p50_ms``, ``p99_ms``, ``max_ms``,
        ``over_budget`` (calls over the budget since the executor was made)."""
        return self._guard.timing()

    def pop_driver_samples(self) -> dict[str, list[float]]:
        """Durations (ms) of the driver calls since the last call, per call (for telemetry)."""
        return self._guard.pop_samples()

    # ------------------------------------------------------------------ requests, waiting
    def pop_requests(self) -> list[Request]:
        """Requests made since the last call (oldest first), for a server to publish."""
        with self._lock:
            return self._requests.pop()

    def stream_position(self) -> StreamPosition:
        """Where the executor's stream is, for the chunk filter in front of :meth:`submit_chunk`."""
        with self._lock:
            return StreamPosition(
                self._loop.episode, self._loop.n // self._R, self._requests.last_id, time.monotonic_ns()
            )

    def waiting_for_chunk(self) -> bool:
        """True when the next tick cannot run until the pending chunk arrives (stepped mode)."""
        with self._lock:
            return self._loop.waiting()

    def wait_for_chunk(self, timeout: float | None = None) -> bool:
        """Block until the loop is no longer waiting (or timeout); True if it may proceed."""
        return self._loop.wait(timeout)

    def abandon_pending(self) -> int:
        """Give up on the request in flight (e.g. the server timed out); returns its id or -1."""
        with self._lock:
            rid = self._requests.abandon()
            if rid >= 0:
                self._arrived.notify_all()
            return rid

    # ------------------------------------------------------------------ outputs
    def plan_value(self, step_time: float) -> np.ndarray | None:
        """The committed plan (unclamped) at a step time, or None where nothing is committed."""
        with self._lock:
            v, _ = self._loop.plan.value(float(step_time))
            return None if v is None else np.array(v, dtype=np.float64)

    def state(self, horizon: int | None = None) -> ExecutorState:
        """A snapshot for ``exec/state``; ``committed`` holds up to ``horizon`` (T_p) steps."""
        horizon = self.cfg.T_p if horizon is None else int(horizon)
        with self._lock:
            lp, rq = self._loop, self._requests
            step = lp.n // self._R
            stream, plan = lp.stream, lp.plan
            ee_pos, ee_vel, grip = lp.measured.snapshot()
            cmd = stream.cmd if stream.cmd is not None else np.zeros(ACTION_DIM)
            return ExecutorState(
                episode=lp.episode,
                step=step,
                step_time=lp.n / self._R,
                ee_pos=ee_pos,
                ee_vel=ee_vel,
                ee_acc=lp.measured.ee_acc.copy(),
                gripper=grip,
                cmd_pos=cmd[0:3].copy(),
                cmd_vel=stream.v.copy(),
                cmd_acc=stream.a.copy(),
                committed_start_step=step,
                committed=plan.rows(step, horizon),
                committed_traj=plan.trajectory_of(stream.chunk),
                active_chunk=stream.chunk,
                delta_last=rq.delay.last,
                t_d=rq.delay.t_d,
                delta_hist=list(rq.delay.hist),
                goal=None if plan.goal is None else plan.goal.copy(),
                waiting=rq.waiting(step),
                in_flight=rq.in_flight,
                counters=dict(self._counters),
                last_request_id=rq.last_id,
                fault=self._guard.fault,
            )

    @property
    def t_d(self) -> int:
        """Current estimate of the delay in steps."""
        with self._lock:
            return self._requests.delay.t_d

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    @property
    def boundaries(self) -> list[BoundaryRecord]:
        """Every chunk boundary of the episode (accepted and stale), in order."""
        with self._lock:
            return list(self._loop.log.boundaries)

    @property
    def next_tick(self) -> int:
        with self._lock:
            return self._loop.n

    def executed_log(self) -> dict[str, np.ndarray]:
        """The per-tick log of the episode as arrays (see :meth:`TickLog.arrays`): ``t``, ``tau``,
        ``step``, ``cmd`` (M, 10), ``ee_pos`` (M, 3), ``chunk``, ``flags``."""
        with self._lock:
            return self._loop.log.arrays()
