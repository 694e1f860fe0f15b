"""The control loop alone (without the Executor's public face): the tick's order of work, the
pacing after a stall, and the stop after a latched fault."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.clock import ManualTime, RealtimeClock, SteppedClock
from common.exec_config import ExecutorConfig
from common.exec_intake import Arrival
from common.exec_loop import ControlLoop
from common.exec_requests import RequestSchedule
from common.exec_types import COUNTER_NAMES, FLAG_FAULT, FLAG_LATE, FLAG_NO_PLAN, FLAG_SPLICE, DriverFaultError
from tests.test_execution import START, TrackerRobot, line_chunk


def make(mode: str = "stepped", robot=None, **kw):
    mt = ManualTime()
    cfg = ExecutorConfig(mode=mode, **kw)
    if mode == "stepped":
        clock = SteppedClock(cfg.dt, cfg.control_hz, time_fn=mt.time)
    else:
        clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    lock = threading.RLock()
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    loop = ControlLoop(
        cfg, robot or TrackerRobot(), clock, lock, threading.Condition(lock), counters, RequestSchedule(cfg, counters)
    )
    return loop, counters, mt


def answer(loop: ControlLoop, q, acts) -> None:
    loop.requests.pending[q.request_id].answered = True
    loop.inbox.append(Arrival(q.request_id, q.obs_step, acts, None, np.zeros(3), {}, loop.step_time_now()))


def test_a_tick_before_the_start_is_refused():
    loop, _, _ = make()
    with pytest.raises(RuntimeError, match="start_episode"):
        loop.tick(None)


def test_the_first_tick_asks_and_holds_then_an_answer_is_spliced_at_its_step():
    loop, c, _ = make(stepped_delay=1)
    loop.start(0)
    made = []
    res = loop.tick(made.append)
    assert res.advanced and res.request is not None and made == [res.request]
    assert loop.log.flags[-1] & FLAG_NO_PLAN and res.command[0:3].tolist() == START.tolist()
    for _ in range(9):
        loop.tick(None)
    assert loop.waiting() and not loop.tick(None).advanced and c["wait_polls"] == 1
    answer(loop, res.request, line_chunk(0, START, [0.002, 0, 0]))
    res = loop.tick(None)
    assert res.advanced and loop.log.flags[-1] & FLAG_SPLICE and loop.log.chunk[-1] == 0
    b = loop.log.boundaries[-1]
    assert (b.effect_step, b.delta, b.accepted) == (1, 1, True) and loop.requests.delay.last == 1


def test_a_stall_skips_to_the_tick_due_now():
    loop, c, mt = make("realtime")
    loop.start(0)
    for _ in range(3):
        loop.clock.wait_until(loop.resync_if_behind())
        loop.tick(None)
    mt.advance(0.155)  # the loop was descheduled
    due = loop.resync_if_behind()
    assert loop.n == 17 and c["skipped_ticks"] == 14 and c["late_ticks"] == 1  # ticks 3..16 never run
    assert due >= loop.stream.t_prev + 0.005
    loop.clock.wait_until(due)
    loop.tick(None)
    assert loop.log.flags[-1] & FLAG_LATE and loop.log.step[-1] == 1


class FailingRobot(TrackerRobot):
    def __init__(self):
        super().__init__()
        self.fail = False

    def read_state(self):
        if self.fail:
            raise OSError("link down")
        return super().read_state()


def test_a_fault_drops_the_plan_and_the_stop_brakes_from_the_command_stream():
    robot = FailingRobot()
    loop, c, _ = make(robot=robot)
    loop.start(0)
    q = loop.tick(None).request
    answer(loop, q, line_chunk(0, START, [0.04, 0, 0]))  # 0.4 m/s
    for _ in range(30):
        loop.tick(None)
    moving = loop.stream.v[0]
    assert moving > 0.3
    robot.fail = True
    res = loop.tick(None)  # read_state raises: this tick is the first stop tick
    assert loop.guard.fault.call == "read_state" and not loop.plan.values and loop.inbox == []
    assert res.advanced and loop.log.flags[-1] == FLAG_FAULT and loop.stream.v[0] < moving
    n = 0
    while not loop.guard.stopped and n < 100:
        loop.tick(None)
        n += 1
    assert np.all(loop.stream.v == 0) and 10 < n < 20 and c["driver_faults"] == 1
    assert not loop.tick(None).advanced


def test_a_start_that_cannot_read_raises_with_the_fault():
    robot = FailingRobot()
    robot.fail = True
    loop, _, _ = make(robot=robot)
    with pytest.raises(DriverFaultError, match="link down"):
        loop.start(0)
    assert loop.guard.stopped and loop.stream.cmd is None
