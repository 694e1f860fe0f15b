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

The executor is composed of parts, each with one responsibility (``docs/ARCHITECTURE.md``):
``exec_config`` (:class:`ExecutorConfig`), ``exec_types`` (flags, counters, the I/O values),
``exec_requests`` (when to ask, T_d, the requests made), ``exec_intake`` (the checks on an
answer, its effect step), ``exec_plan`` (the committed plan and the splice), ``exec_command``
(the command and its limits), ``exec_driver`` (driver calls, watchdog, fault latch) and
``exec_log`` (the tick log and boundaries). :class:`Executor` composes them under one lock and
runs the tick; everything public is importable from here.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable

import numpy as np

from common.clock import StepClock, make_clock, reset_thread_priority, set_thread_realtime_priority
from common.exec_command import CommandStream
from common.exec_config import ExecutorConfig
from common.exec_driver import FAILED, DriverGuard, Measured, describe, finite_state
from common.exec_intake import Arrival, check_chunk, effect_step
from common.exec_log import TickLog
from common.exec_plan import CommittedPlan
from common.exec_requests import RequestSchedule
from common.exec_types import (
    CLAMP_MASK,
    COUNTER_NAMES,
    DRIVER_CALLS,
    FLAG_CLAMP_ACC,
    FLAG_CLAMP_GRIPPER,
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
    MIN_DT,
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


class Executor:
    """Drives a :class:`Robot` from committed chunks; see the module docstring.

    The parts hold the state; the executor runs the tick over them. One re-entrant lock
    (``_lock``, shared with the driver guard) covers every part: the control thread holds it
    through a tick except around the ``command``/``advance`` driver calls, other threads for
    their call."""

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
        self._h = 1.0 / cfg.control_hz  # control period, s
        self._lock = threading.RLock()
        self._arrived = threading.Condition(self._lock)
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)  # one dict for the episode, shared by the parts
        self._requests = RequestSchedule(cfg, self._counters)  # request ids grow across episodes
        # the watchdog and the fault latch are kept across episodes (a fault outlives its episode)
        self._guard = DriverGuard(cfg, clock, self._lock, self._counters, robot.is_simulated, self._latch)
        self._init_episode_state(0)

    # ------------------------------------------------------------------ episode
    def _init_episode_state(self, episode: int) -> None:
        self._episode = int(episode)
        self._n = 0  # next tick to run
        self._prepared_step = -1  # step whose start-of-step work (observe/trigger) is done
        self._resynced = False  # the loop skipped ticks before the next one (a stall)
        for k in self._counters:
            self._counters[k] = 0
        self._requests.start_episode(self._episode)
        self._guard.start_episode()
        self._plan = CommittedPlan()
        self._stream = CommandStream(self.cfg, self._counters)
        self._measured = Measured(self._h)
        self._log = TickLog()
        self._inbox: list[Arrival] = []  # answers queued for the control thread

    def start_episode(self, episode: int) -> None:
        """Reset plan, statistics, counters and logs; restart the clock (step 0 = now).

        The command stream starts at rest at the robot's current pose (position clipped into the
        workspace). Answers to requests of earlier episodes are rejected as old. Raises
        :class:`DriverFaultError` while a fault is latched (see :meth:`clear_fault`), and latches
        one when the start state cannot be read or is not finite (nothing is commanded then).
        """
        if not isinstance(episode, (int, np.integer)) or episode < 0:
            raise ValueError(f"episode: must be an integer >= 0, got {episode!r}")
        g = self._guard
        with self._lock:
            if g.fault is not None:
                raise DriverFaultError(g.fault)
            self._init_episode_state(int(episode))
            st = g.call("read_state", self.robot.read_state)
            if st is not FAILED and not finite_state(st):
                self._latch("read_state", "nonfinite", f"read_state() returned a non-finite state at the start: {describe(st)}")
            if g.fault is not None:
                g.end_stop()
                raise DriverFaultError(g.fault)
            cmd = self._stream.initial(st.as_action())
            self._measured.state = st
            self.clock.start()
            self._stream.start(cmd, self.clock.now())
            self._arrived.notify_all()

    # ------------------------------------------------------------------ chunks in
    def submit_chunk(self, request_id: int, obs_step: int, actions: np.ndarray | None = None,
                     trajectory=None, goal: np.ndarray | None = None, meta: dict | None = None) -> str:
        """Hand in the answer to a request (any thread). Never raises on bad data.

        ``actions`` (T_p, 10) for steps obs_step..obs_step+T_p-1 and/or a refined
        ``trajectory`` (10-D, absolute step time); when a trajectory is given it is what the robot
        follows. Returns ``"queued"`` (δ and staleness are decided on the control thread, see
        :attr:`boundaries`) or the rejection: ``"invalid"``, ``"unknown"``, ``"old"``,
        ``"duplicate"``.
        """
        with self._lock:
            self._counters["chunks_received"] += 1
            p = self._requests.admit(request_id, obs_step, self._plan.newest)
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
            self._inbox.append(Arrival(q.request_id, q.obs_step, acts, trajectory, g,
                                       dict(meta) if isinstance(meta, dict) else {}, self._step_time_now()))
            self._arrived.notify_all()
            return "queued"

    def _step_time_now(self) -> float:
        return self._n / self._R if self.cfg.mode == "stepped" else self.clock.step_time()

    def _apply_arrivals(self, step: int, tau: float) -> None:
        """Take in the queued answers due by step time ``tau``: δ, the boundary, the splice."""
        if not self._inbox:
            return
        keep: list[Arrival] = []
        rq, c = self._requests, self._counters
        for arr in self._inbox:
            p = rq.pending.get(arr.request_id)
            effect = effect_step(arr, p is not None and not p.abandoned, self.cfg, step, tau)
            if effect is None:
                keep.append(arr)  # held until its step comes
                continue
            rec = self._plan.commit(arr, effect, p, self.cfg)
            rq.delivered(arr.request_id, p, rec.delta)  # every δ feeds T_d, stale ones too
            self._log.boundaries.append(rec)
            if rec.accepted:
                c["chunks_accepted"] += 1
            else:
                c["chunks_stale"] += 1
                rq.retry = True
        self._inbox = keep

    def _pva_at(self, step: int) -> np.ndarray:
        """(3, 10) the plan's state at ``step`` (the active chunk's), else the command stream's."""
        pva = self._plan.pva(step, self._stream.chunk)
        return pva if pva is not None else self._stream.pva()

    # ------------------------------------------------------------------ the tick
    def tick(self) -> TickResult:
        """Run one control tick (does not wait for its due time; :meth:`run` does).

        With a fault latched, the tick is a stop tick (see :meth:`_tick_stop`): from the command
        stream alone, never from the plan or a measurement."""
        g = self._guard
        with self._lock:
            if self._stream.cmd is None:
                raise RuntimeError("start_episode() must be called before tick()")
            g.begin_tick()
            result = self._tick_plan() if g.fault is None else None
            if g.fault is not None:  # latched before this tick, or by observe/read_state in it
                result = self._tick_stop()
        if result.advanced:
            if self.cfg.mode == "realtime":
                # the command leaves now: the next one is limited over the time since this instant,
                # so a delay between computing and sending (preemption) cannot shorten the next
                # interval as the driver sees it
                with self._lock:
                    t_send = self.clock.now()
                    self._stream.sent(t_send, result.command)
                    self._log.retime_last(t_send)
            if g.call("command", self.robot.command, result.command) is not FAILED:
                g.call("advance", self.robot.advance)
        with self._lock:
            g.end_tick()
            if g.fault is not None and not g.stopped and not np.any(self._stream.v):
                g.stopped = True  # at rest: the last command sent is the hold
                log.warning("episode %d: stopped after the driver fault (%s)", self._episode, g.fault.reason)
            faulted = g.fault is not None
        if result.request is not None and self.on_request is not None and not faulted:
            self.on_request(result.request)
        return result

    def _tick_plan(self) -> TickResult | None:
        """A normal tick up to the command (None: a driver fault was latched on the way); the
        lock is held (by :meth:`tick`), as in every ``_tick_*``."""
        n = self._n
        if self.cfg.mode == "stepped":
            self.clock.wait_tick(n)  # stepped time is the tick count; never sleeps
        step = n // self._R
        tau = n / self._R
        rq = self._requests
        request = None
        # start-of-step work runs on the first tick of each step (tick n % R == 0 unless the
        # realtime loop skipped ticks to catch up)
        if self._prepared_step != step:
            self._prepared_step = step
            obs = self._guard.call("observe", self.robot.observe)
            if obs is FAILED:
                return None
            rq.observe(step, obs)
            rq.check_lost(step)
            self._apply_arrivals(step, tau)
            request = rq.maybe_request(step, self._plan.slice, self._pva_at)
            self._plan.prune(step)
        else:
            self._apply_arrivals(step, tau)
        if rq.waiting(step):
            self._counters["wait_polls"] += 1
            return TickResult(False, n, tau, request, None)
        return self._tick_command(n, step, tau, request)

    def _tick_command(self, n: int, step: int, tau: float, request: Request | None) -> TickResult | None:
        g, stream = self._guard, self._stream
        st = g.call("read_state", self.robot.read_state)
        if st is FAILED:
            return None
        if not finite_state(st):
            # never command from it: the stop runs from the command stream alone
            self._latch("read_state", "nonfinite", f"read_state() returned a non-finite state: {describe(st)}")
            return None
        if g.following_error(st.ee_pos, stream.cmd[0:3]):
            return None
        self._measured.update(st)
        flags = 0
        t_cmd = self.clock.now()
        if self.cfg.mode == "realtime":
            # the limits hold over the real time since the previous command
            dt = max(t_cmd - stream.t_prev, MIN_DT)
            late = t_cmd - self.clock.tick_time(n)
            if self._resynced or late > self._h:
                flags |= FLAG_LATE
                if not self._resynced:
                    self._counters["late_ticks"] += 1
            self._resynced = False
        else:
            dt = self._h
        if self._plan.spliced:
            flags |= FLAG_SPLICE
            self._plan.spliced = False
        cmd, f2, chunk = stream.next(self._plan, tau, n, t_cmd, dt)
        flags |= f2
        if flags & CLAMP_MASK:
            self._counters["clamps"] += 1
        self._log.append(t_cmd, tau, step, cmd, np.array(st.ee_pos, dtype=np.float64), chunk, flags)
        self._counters["ticks"] += 1
        self._n = n + 1
        return TickResult(True, n, tau, request, cmd.copy())

    def _tick_stop(self) -> TickResult:
        """One tick of the stop after a fault: brake to rest within the limits, from the command
        stream alone (no plan, no measurement); nothing once at rest or when commands fail."""
        n, g = self._n, self._guard
        tau = n / self._R
        if g.stopped or not g.stop_cmds:
            g.stopped = True
            return TickResult(False, n, tau, None, None)
        t_cmd = self.clock.now()
        dt = max(t_cmd - self._stream.t_prev, MIN_DT) if self.cfg.mode == "realtime" else self._h
        cmd = self._stream.brake(n, t_cmd, dt)
        st = self._measured.state
        last = st.ee_pos if st is not None else cmd[0:3]  # the last finite measurement
        self._log.append(t_cmd, tau, n // self._R, cmd, np.array(last, dtype=np.float64), -1, FLAG_FAULT)
        self._counters["ticks"] += 1
        self._n = n + 1
        return TickResult(True, n, tau, None, cmd.copy())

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
        done = 0
        realtime = self.cfg.mode == "realtime"
        fifo = set_thread_realtime_priority(self.cfg.rt_priority) if realtime and self.cfg.rt_priority > 0 else False
        self.sched_fifo = fifo
        try:
            while (n_ticks is None or done < n_ticks) and not (stop is not None and stop.is_set()):
                if self._guard.fault is not None and self._guard.stopped:
                    break  # latched and at rest: nothing more to run until the fault is cleared
                if realtime:
                    self.clock.wait_until(self._resync_if_behind())
                if self.tick().advanced:
                    done += 1
                else:
                    self.wait_for_chunk(timeout=wait_timeout)
        finally:
            if fifo:
                reset_thread_priority()
        return done

    def _resync_if_behind(self) -> float:
        """Catch-up rule; returns when the next tick may run (s since the episode start).

        A tick may run at its due time, and no sooner than half a period after the previous
        command. A next tick that is overdue by a period or more at that time is skipped, with
        every tick missed since, to the tick due then: missed ticks are never replayed. The first
        tick run in a step does that step's start work (observation, trigger) even when the
        step's first ticks were skipped."""
        with self._lock:
            not_before = self._stream.t_prev + 0.5 * self._h
            now_tick = int(math.floor(max(self.clock.now(), not_before) / self._h))
            behind = now_tick - self._n
            if behind > 0:
                self._counters["skipped_ticks"] += behind
                self._counters["late_ticks"] += 1  # one stall
                self._resynced = True
                self._n = now_tick
            return max(self.clock.tick_time(self._n), not_before)

    # ------------------------------------------------------------------ faults
    def _latch(self, call: str, kind: str, reason: str) -> None:
        """Latch a fault (lock held): drop the plan, stop using measurements, start the stop."""
        if self._guard.fault is not None:
            return
        n = self._n
        fault = DriverFault(call=call, kind=kind, reason=reason, episode=self._episode, tick=n, step_time=n / self._R)
        self._guard.latch(fault, can_brake=self._stream.cmd is not None)
        self._plan.clear()
        self._inbox = []
        self._requests.drop()
        self._arrived.notify_all()

    def report_fault(self, call: str, kind: str, reason: str) -> None:
        """Latch a fault found outside the tick (the shell's episode API: ``reset``, ``done``).

        A failed ``reset`` leaves nothing to brake (no command is sent); any other call is
        followed by the stop, as for a fault inside a tick."""
        with self._lock:
            self._latch(call, kind, reason)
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
            return StreamPosition(self._episode, self._n // self._R, self._requests.last_id, time.monotonic_ns())

    def waiting_for_chunk(self) -> bool:
        """True when the next tick cannot run until the pending chunk arrives (stepped mode)."""
        with self._lock:
            return self._requests.waiting(self._n // self._R)

    def wait_for_chunk(self, timeout: float | None = None) -> bool:
        """Block until the loop is no longer waiting (or timeout); True if it may proceed."""
        with self._arrived:
            return self._arrived.wait_for(lambda: not self._requests.waiting(self._n // self._R), timeout=timeout)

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
            v, _ = self._plan.value(float(step_time))
            return None if v is None else np.array(v, dtype=np.float64)

    def state(self, horizon: int | None = None) -> ExecutorState:
        """A snapshot for ``exec/state``; ``committed`` holds up to ``horizon`` (T_p) steps."""
        horizon = self.cfg.T_p if horizon is None else int(horizon)
        with self._lock:
            step = self._n // self._R
            stream, rq, plan = self._stream, self._requests, self._plan
            ee_pos, ee_vel, grip = self._measured.snapshot()
            cmd = stream.cmd if stream.cmd is not None else np.zeros(ACTION_DIM)
            return ExecutorState(
                episode=self._episode, step=step, step_time=self._n / self._R, ee_pos=ee_pos, ee_vel=ee_vel,
                ee_acc=self._measured.ee_acc.copy(), gripper=grip, cmd_pos=cmd[0:3].copy(), cmd_vel=stream.v.copy(),
                cmd_acc=stream.a.copy(), committed_start_step=step, committed=plan.rows(step, horizon),
                committed_traj=plan.trajectory_of(stream.chunk), active_chunk=stream.chunk,
                delta_last=rq.delay.last, t_d=rq.delay.t_d, delta_hist=list(rq.delay.hist),
                goal=None if plan.goal is None else plan.goal.copy(), waiting=rq.waiting(step),
                in_flight=rq.in_flight, counters=dict(self._counters), last_request_id=rq.last_id,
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
            return list(self._log.boundaries)

    @property
    def next_tick(self) -> int:
        with self._lock:
            return self._n

    def executed_log(self) -> dict[str, np.ndarray]:
        """The per-tick log of the episode as arrays (see :meth:`TickLog.arrays`): ``t``, ``tau``,
        ``step``, ``cmd`` (M, 10), ``ee_pos`` (M, 3), ``chunk``, ``flags``."""
        with self._lock:
            return self._log.arrays()
