"""The control thread's side of the executor: the tick and the paced loop of ticks.

One tick: at a step start, the observation, lost requests, the answers due (δ, boundary,
splice) and the trigger; then the measurement, the command from the plan and its log row; after
a driver fault, a stop tick from the command stream alone. The loop paces ticks on the realtime
clock (a stall skips to the tick due now, never replays) and waits on the stepped clock.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Callable

import numpy as np

from common.clock import StepClock
from common.exec_command import CommandStream
from common.exec_config import ExecutorConfig
from common.exec_driver import FAILED, DriverGuard, Measured, describe, finite_state
from common.exec_intake import Arrival, arrival_step, effect_step
from common.exec_log import TickLog
from common.exec_plan import CommittedPlan
from common.exec_requests import RequestSchedule
from common.exec_types import (
    CLAMP_MASK,
    FLAG_FAULT,
    FLAG_LATE,
    FLAG_SPLICE,
    MIN_DT,
    DriverFault,
    DriverFaultError,
    Request,
    TickResult,
)
from common.robot import Robot

log = logging.getLogger("lago.executor")


class ControlLoop:
    """Ticks over the executor's parts.

    Per episode (new at :meth:`reset`): the tick counter ``n``, the committed ``plan``, the
    command ``stream``, the ``measured`` state, the tick ``log`` and the ``inbox`` of answers
    queued for the control thread. Across episodes: the driver ``guard`` (made here; the faults
    it finds latch through :meth:`latch`); ``requests`` and ``counters`` are the executor's.
    ``lock`` is the executor's one re-entrant lock and ``arrived`` its condition: :meth:`start`,
    :meth:`tick`, :meth:`wait` and the pacing in :meth:`run` take the lock, every other method
    runs with it held.
    """

    def __init__(
        self,
        cfg: ExecutorConfig,
        robot: Robot,
        clock: StepClock,
        lock,
        arrived: threading.Condition,
        counters: dict[str, int],
        requests: RequestSchedule,
    ) -> None:
        self.cfg = cfg
        self.robot = robot
        self.clock = clock
        self._lock = lock
        self._arrived = arrived
        self._counters = counters
        self.requests = requests
        self._R = cfg.ticks_per_step
        self._h = 1.0 / cfg.control_hz  # control period, s
        self.guard = DriverGuard(cfg, clock, lock, counters, robot.is_simulated, self.latch)
        self.reset(0)

    def reset(self, episode: int) -> None:
        """Everything of an episode afresh (counters zeroed, request ids kept)."""
        self.episode = int(episode)
        self.n = 0  # next tick to run
        self._prepared_step = -1  # step whose start-of-step work (observe/trigger) is done
        self._resynced = False  # the loop skipped ticks before the next one (a stall)
        for k in self._counters:
            self._counters[k] = 0
        self.requests.start_episode(self.episode)
        self.guard.start_episode()
        self.plan = CommittedPlan()
        self.stream = CommandStream(self.cfg, self._counters)
        self.measured = Measured(self._h)
        self.log = TickLog()
        self.inbox: list[Arrival] = []

    def start(self, episode: int) -> None:
        """A new episode from the robot's current pose, at rest; step 0 = now. Raises
        :class:`DriverFaultError` when the start state cannot be read or is not finite."""
        g = self.guard
        with self._lock:
            self.reset(episode)
            st = g.call("read_state", self.robot.read_state)
            if st is not FAILED and not finite_state(st):
                self.latch(
                    "read_state", "nonfinite", f"read_state() returned a non-finite state at the start: {describe(st)}"
                )
            if g.fault is not None:
                g.end_stop()  # nothing commanded yet: nothing to brake
                raise DriverFaultError(g.fault)
            cmd = self.stream.initial(st.as_action())
            self.measured.state = st
            self.clock.start()
            self.stream.start(cmd, self.clock.now())
            self._arrived.notify_all()

    def step_time_now(self) -> float:
        return self.n / self._R if self.cfg.mode == "stepped" else self.clock.step_time()

    def waiting(self) -> bool:
        """Stepped clock: the next tick waits for the answer in flight."""
        return self.requests.waiting(self.n // self._R)

    def wait(self, timeout: float | None) -> bool:
        """Block until the next tick may run (or timeout); True if it may."""
        with self._arrived:
            return self._arrived.wait_for(lambda: not self.waiting(), timeout=timeout)

    # ------------------------------------------------------------------ the tick
    def tick(self, on_request: Callable[[Request], None] | None) -> TickResult:
        """One control tick; ``on_request`` gets a request it made (unless a fault is latched)."""
        g = self.guard
        with self._lock:
            if self.stream.cmd is None:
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
                    result.command[0:3] = self.stream.lead_to(t_send)
                    self.stream.sent(t_send, result.command)
                    self.log.retime_last(t_send, result.command[0:3])
            if g.call("command", self.robot.command, result.command) is not FAILED:
                g.call("advance", self.robot.advance)
        with self._lock:
            g.end_tick()
            if g.fault is not None and not g.stopped and not np.any(self.stream.v):
                g.stopped = True  # at rest: the last command sent is the hold
                log.warning("episode %d: stopped after the driver fault (%s)", self.episode, g.fault.reason)
            faulted = g.fault is not None
        if result.request is not None and on_request is not None and not faulted:
            on_request(result.request)
        return result

    def _tick_plan(self) -> TickResult | None:
        """A normal tick up to the command (None: a driver fault was latched on the way)."""
        n = self.n
        if self.cfg.mode == "stepped":
            self.clock.wait_tick(n)  # stepped time is the tick count; never sleeps
        step = n // self._R
        tau = n / self._R
        rq = self.requests
        request = None
        # start-of-step work runs on the first tick of each step (tick n % R == 0 unless the
        # realtime loop skipped ticks to catch up)
        if self._prepared_step != step:
            self._prepared_step = step
            obs = self.guard.call("observe", self.robot.observe)
            if obs is FAILED:
                return None
            rq.observe(step, obs)
            rq.check_lost(step)
            self._apply_arrivals(step, tau)
            request = rq.maybe_request(step, self.plan.slice, self._pva_at, self._steps_ahead)
            self.plan.prune(step)
        else:
            self._apply_arrivals(step, tau)
        if rq.waiting(step):
            self._counters["wait_polls"] += 1
            return TickResult(False, n, tau, request, None)
        return self._tick_command(n, step, tau, request)

    def _tick_command(self, n: int, step: int, tau: float, request: Request | None) -> TickResult | None:
        g, stream = self.guard, self.stream
        st = g.call("read_state", self.robot.read_state)
        if st is FAILED:
            return None
        if not finite_state(st):
            # never command from it: the stop runs from the command stream alone
            self.latch("read_state", "nonfinite", f"read_state() returned a non-finite state: {describe(st)}")
            return None
        if g.following_error(st.ee_pos, stream.cmd[0:3]):
            return None
        self.measured.update(st)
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
        if self.plan.spliced:
            flags |= FLAG_SPLICE
            self.plan.spliced = False
        if self.cfg.mode == "realtime":
            # the plan where it is when this command leaves, not where it was when the tick was
            # due: a plan sampled at nominal times but sent at jittered ones has the jitter as
            # jerk, and its speed over the real intervals tripped the acceleration bound
            tau_cmd = tau + (t_cmd - self.clock.tick_time(n)) / (self._h * self._R)
            cmd, f2, chunk = stream.next(self.plan, tau_cmd, n, t_cmd, dt, real_time=True)
        else:
            cmd, f2, chunk = stream.next(self.plan, tau, n, t_cmd, dt)
        flags |= f2
        if flags & CLAMP_MASK:
            self._counters["clamps"] += 1
        self.log.append(t_cmd, tau, step, cmd, np.array(st.ee_pos, dtype=np.float64), chunk, flags)
        self._counters["ticks"] += 1
        self.n = n + 1
        return TickResult(True, n, tau, request, cmd.copy())

    def _tick_stop(self) -> TickResult:
        """One tick of the stop after a fault: brake to rest within the limits, from the command
        stream alone (no plan, no measurement); nothing once at rest or when commands fail."""
        n, g = self.n, self.guard
        tau = n / self._R
        if g.stopped or not g.stop_cmds:
            g.stopped = True
            return TickResult(False, n, tau, None, None)
        t_cmd = self.clock.now()
        dt = max(t_cmd - self.stream.t_prev, MIN_DT) if self.cfg.mode == "realtime" else self._h
        cmd = self.stream.brake(n, t_cmd, dt)
        st = self.measured.state
        last = st.ee_pos if st is not None else cmd[0:3]  # the last finite measurement
        self.log.append(t_cmd, tau, n // self._R, cmd, np.array(last, dtype=np.float64), -1, FLAG_FAULT)
        self._counters["ticks"] += 1
        self.n = n + 1
        return TickResult(True, n, tau, None, cmd.copy())

    def _apply_arrivals(self, step: int, tau: float) -> None:
        """Take in the queued answers due by step time ``tau``: δ, the boundary, the splice."""
        if not self.inbox:
            return
        keep: list[Arrival] = []
        rq, c = self.requests, self._counters
        for arr in self.inbox:
            p = rq.pending.get(arr.request_id)
            announced = p.request.effect_step if p is not None and not p.abandoned else None
            effect = effect_step(announced, self.cfg, step, tau)
            if effect is None:
                keep.append(arr)  # held until its step comes
                continue
            if arr.request_id < self.plan.newest:
                # a newer chunk was committed since this one was handed in (both arrived within
                # one tick, the newer first): never go back to an older plan
                c["rejected_old"] += 1
                continue
            rec = self.plan.commit(arr, effect, p, self.cfg)
            # every answer's latency feeds T_d, stale ones too: arrival, not the effect it waited for
            rq.delivered(arr.request_id, p, arrival_step(tau) - arr.obs_step)
            if rec.held:
                rq.shift_schedule(rec.held)
            self.log.boundaries.append(rec)
            if rec.accepted:
                c["chunks_accepted"] += 1
            else:
                c["chunks_stale"] += 1
                rq.retry = True
        self.inbox = keep

    def _steps_ahead(self, step: int) -> int:
        """How many steps from ``step`` on the plan covers (up to the stale bound)."""
        return self.plan.steps_ahead(step, self.cfg.usable + 1)

    def _pva_at(self, step: int) -> np.ndarray:
        """(3, 10) the plan's state at ``step`` (the chunk in force there), else the command stream's."""
        pva = self.plan.pva(step)
        return pva if pva is not None else self.stream.pva()

    # ------------------------------------------------------------------ the loop
    def run(
        self, tick: Callable[[], TickResult], n_ticks: int | None, stop: threading.Event | None, wait_timeout: float
    ) -> int:
        """Run ``tick`` ``n_ticks`` times (or until ``stop`` is set, or the stop after a fault is
        complete), paced on the realtime clock; returns the ticks that advanced."""
        done = 0
        realtime = self.cfg.mode == "realtime"
        g = self.guard
        while (n_ticks is None or done < n_ticks) and not (stop is not None and stop.is_set()):
            if g.fault is not None and g.stopped:
                break  # latched and at rest: nothing more to run until the fault is cleared
            if realtime:
                self.clock.wait_until(self.resync_if_behind())
            if tick().advanced:
                done += 1
            else:
                self.wait(wait_timeout)
        return done

    def resync_if_behind(self) -> float:
        """Catch-up rule; returns when the next tick may run (s since the episode start).

        A tick may run at its due time, and no sooner than half a period after the previous
        command. A next tick that is overdue by a period or more at that time is skipped, with
        every tick missed since, to the tick due then: missed ticks are never replayed. The first
        tick run in a step does that step's start work (observation, trigger) even when the
        step's first ticks were skipped."""
        with self._lock:
            not_before = self.stream.t_prev + 0.5 * self._h
            now_tick = int(math.floor(max(self.clock.now(), not_before) / self._h))
            behind = now_tick - self.n
            if behind > 0:
                self._counters["skipped_ticks"] += behind
                self._counters["late_ticks"] += 1  # one stall
                self._resynced = True
                self.n = now_tick
            return max(self.clock.tick_time(self.n), not_before)

    # ------------------------------------------------------------------ faults
    def latch(self, call: str, kind: str, reason: str) -> None:
        """Latch a fault: drop the plan, stop using measurements, start the stop."""
        if self.guard.fault is not None:
            return
        n = self.n
        fault = DriverFault(call=call, kind=kind, reason=reason, episode=self.episode, tick=n, step_time=n / self._R)
        self.guard.latch(fault, can_brake=self.stream.cmd is not None)
        self.plan.clear()
        self.inbox = []
        self.requests.drop()
        self._arrived.notify_all()
