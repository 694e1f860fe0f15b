"""The request schedule alone: T_d from δ, eq. 4, one request in flight, retries, the answer's id checks."""

from __future__ import annotations

import numpy as np

from common.exec_config import ExecutorConfig
from common.exec_requests import DelayEstimate, RequestSchedule, observation_window
from common.exec_types import COUNTER_NAMES
from common.robot import Observation


def obs(k: float, cams=("ext0",)) -> Observation:
    return Observation(np.array([k, 0.0], dtype=np.float32), {c: np.full((2, 2, 3), int(k), np.uint8) for c in cams})


def schedule(**kw) -> tuple[RequestSchedule, dict]:
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    rq = RequestSchedule(ExecutorConfig(**kw), counters)
    return rq, counters


def no_plan(start, n):
    return None


def ask(rq: RequestSchedule, step: int):
    rq.observe(step, obs(step))
    return rq.maybe_request(step, no_plan, lambda s: np.zeros((3, 10)))


def test_delay_estimate_is_the_ceiled_percentile_of_recent_deltas_within_0_and_T_a_minus_1():
    d = DelayEstimate(ExecutorConfig(td_window=4, td_percentile=50.0))
    assert (d.t_d, d.last) == (1, -1)  # td_initial before any δ
    got = [d.add(x) for x in (2, 2, 3, 5, 5, 0, 0, 0, 12)]
    # windows: [2] [2 2] [2 2 3] [2 2 3 5] [2 3 5 5] [3 5 5 0] [5 5 0 0] [5 0 0 0] [0 0 0 12]
    assert got == [2, 2, 2, 3, 4, 4, 3, 0, 0]
    assert d.add(40) == 6  # [0 0 12 40]
    assert d.add(40) == 7  # [0 12 40 40]: 26, capped at T_a - 1
    assert d.last == 40
    assert d.hist[-1] == 2 and d.hist[0] == 3 and sum(d.hist) == 11  # last bin: δ > usable (15)


def test_observation_window_repeats_the_first_and_keeps_common_cameras():
    hist = [(3, obs(3, ("a", "b"))), (4, obs(4, ("a",)))]
    low, imgs = observation_window(hist, 4, 3)
    assert low.dtype == np.float32 and low[:, 0].tolist() == [3, 3, 4]
    assert list(imgs) == ["a"] and imgs["a"].shape == (3, 2, 2, 3) and imgs["a"][:, 0, 0, 0].tolist() == [3, 3, 4]


def test_requests_follow_eq4_with_one_in_flight():
    rq, c = schedule()  # T_a 8, T_d 1: every 7 steps
    first = ask(rq, 0)
    assert first.request_id == 0 and rq.in_flight == 0 and first.deadline_step == 15
    assert ask(rq, 1) is None  # in flight
    rq.delivered(0, rq.pending[0], 1)
    assert rq.in_flight == -1 and rq.delay.t_d == 1
    assert [ask(rq, s) for s in range(2, 7)] == [None] * 5
    q = ask(rq, 7)
    assert q.request_id == 1 and q.obs_step == 7 and c["requests"] == 2
    assert [r.request_id for r in rq.pop()] == [0, 1] and rq.pop() == []


def test_a_failed_request_is_retried_at_the_next_step_start():
    rq, c = schedule()
    ask(rq, 0)
    rq.fail(0)
    assert rq.pending[0].answered and rq.retry and rq.in_flight == -1
    assert ask(rq, 1).request_id == 1  # not waiting for t⁻ + T_a − T_d


def test_a_request_past_its_deadline_is_lost_and_abandon_gives_up_on_it():
    rq, c = schedule(usable_len=3)
    ask(rq, 0)
    rq.check_lost(3)
    assert rq.in_flight == 0
    rq.check_lost(4)
    assert rq.in_flight == -1 and rq.pending[0].abandoned and c["requests_lost"] == 1
    ask(rq, 4)
    assert rq.abandon() == 1 and rq.abandon() == -1 and c["requests_lost"] == 2


def test_admit_checks_the_answer_id():
    rq, c = schedule()
    q = ask(rq, 0)
    assert rq.admit("x", 0, -1) == "invalid"
    assert rq.admit(5, 0, -1) == "unknown"
    assert rq.admit(-1, 0, -1) == "old"
    assert rq.admit(q.request_id, 1, -1) == "invalid"  # another step's observation
    assert rq.retry and rq.in_flight == -1
    assert rq.admit(q.request_id, 0, -1) == "duplicate"
    q2 = ask(rq, 1)
    assert rq.admit(q2.request_id, 1, 9) == "old"  # a newer chunk drives the robot
    rq.start_episode(1)
    assert rq.admit(q2.request_id, 1, -1) == "old"  # an earlier episode's id
    assert (c["rejected_invalid"], c["rejected_unknown"], c["rejected_old"], c["rejected_duplicate"]) == (2, 1, 3, 1)


def test_admit_returns_the_bookkeeping_of_a_good_answer():
    rq, _ = schedule()
    q = ask(rq, 0)
    p = rq.admit(np.int64(q.request_id), 0, -1)
    assert p.request is q and not p.answered


def test_pending_is_bounded_and_forgotten_ids_are_old():
    rq, _ = schedule(keep_requests=3)
    for s in range(6):
        ask(rq, s)
        rq.fail(rq.in_flight)
    assert sorted(rq.pending) == [3, 4, 5]
    assert rq.admit(1, 1, -1) == "old" and rq.admit(9, 1, -1) == "unknown"


def test_stepped_waits_for_the_answer_at_t_plus_d():
    rq, _ = schedule(mode="stepped", stepped_delay=2)
    q = ask(rq, 0)
    assert q.effect_step == 2 and q.effect_pva.shape == (3, 10)
    assert [rq.waiting(s) for s in range(4)] == [False, False, True, True]
    rq.pending[0].answered = True
    assert not rq.waiting(2)
    rt, _ = schedule()
    ask(rt, 0)
    assert not rt.waiting(5)  # never on the realtime clock


def test_condition_is_the_committed_plan_shifted_by_forced_shift():
    rq, _ = schedule(forced_shift=2)
    plan = {k: np.full(10, float(k)) for k in range(20)}

    def committed(start, n):
        return np.stack([plan[k] for k in range(start, start + n)])

    rq.observe(3, obs(3))
    q = rq.maybe_request(3, committed, lambda s: np.zeros((3, 10)))
    assert q.future_actions.dtype == np.float32 and q.future_actions[:, 0].tolist() == [5, 6, 7, 8]
    assert rq.pending[0].condition[:, 0].tolist() == [5, 6, 7, 8]
    assert rq.pending[0].aligned[:, 0].tolist() == [3, 4, 5, 6]
