"""Bounded work per message in the refiner: every refinement is capped in pieces and
evaluations whatever the chunk's values, answers within a time and memory bound, counts what a
cap cut short, and keeps no state per chunk (docs/ARCHITECTURE.md, "Work caps").

Messages are built with ``model_construct`` (no validation), so the service is tested against
what any decoder might let through, not only what ``common.messages`` accepts today.
"""

from __future__ import annotations

import dataclasses
import gc
import tracemalloc

import numpy as np
import pytest

from common.config import StackConfig
from common.messages import PlannedChunk
from services.refiner import minco, optimize
from services.refiner.optimize import WorkCapExceeded, lbfgs, refine
from services.refiner.server import RefinerService
from tests.conftest import bounded as _bounded
from tests.refiner import paper_params


#: CPU seconds of the calling thread (other processes' load does not count; tracemalloc's
#: overhead does): generous, the point is "not hours". Refusals take milliseconds
TIME_S = 2.0
WORK_S = 5.0  # a case that plans or solves
PEAK_MB = 200.0
STILL = [0.5, 0.0, 0.2, 1, 0, 0, 0, 1, 0, 1.0]  # an action inside the workspace


def bounded(fn, *args, seconds: float = TIME_S, **kw):
    return _bounded(fn, *args, seconds=seconds, peak_mb=PEAK_MB, **kw)


def hostile_keypoints(k: int = 64, seed: int = 0, bound: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.zeros((k, 10))
    kp[:, :3] = rng.uniform(-bound, bound, (k, 3))
    kp[:, 3:9] = rng.uniform(-1.0, 1.0, (k, 6))
    kp[:, 9] = rng.integers(0, 2, k)
    return kp


def far_start(v: float = 10.0) -> np.ndarray:
    """A start state at ±v in every row (m, m/step, m/step²), far from any keypoint."""
    pva = np.full((3, 10), v)
    pva[:, 1::2] = -v
    return pva


def planned(actions: np.ndarray, pva=None, rid: int = 1) -> PlannedChunk:
    kw = {} if pva is None else {"effect_step": 0, "effect_pva": np.asarray(pva, float)}
    return PlannedChunk.model_construct(
        request_id=rid,
        episode=0,
        obs_step=0,
        actions=np.asarray(actions, np.float32),
        goal=np.asarray(actions[-1, :3], np.float32),
        variant="v",
        model_id="m",
        inference_ms=1.0,
        source="policy",
        trigger="none",
        plan_ms=0.0,
        plan_failed=False,
        **kw,
    )


MODES = [(tm, w) for tm in ("fixed", "fixed_total", "free") for w in (None, 1e7)]


@pytest.mark.parametrize("time_mode,weight", MODES)
@pytest.mark.parametrize("case", ["samples10", "start10", "start-10", "start1e3", "samples10_start10"])
def test_refine_is_bounded_whatever_the_chunk_values(time_mode, weight, case):
    prm = paper_params(time_mode=time_mode, waypoint_weight=weight)
    kp = hostile_keypoints() if case.startswith("samples10") else np.tile(STILL, (16, 1))
    head = None
    if "start" in case:
        head = far_start({"start10": 10.0, "start-10": -10.0, "start1e3": 1e3, "samples10_start10": 10.0}[case])
    traj, res = bounded(refine, kp, head, prm, seconds=WORK_S)
    assert res.evaluations <= prm.max_evaluations
    assert res.iterations <= (1 + prm.penalty_retries) * prm.max_iter
    assert np.all(np.isfinite(traj.coeffs)) and np.all(np.isfinite(traj.durations))
    assert traj.durations.max() <= prm.max_duration_cap
    assert res.bounds_ok or res.reason  # a chunk no trajectory can follow within the limits is flagged
    assert res.work_cap in ("", "evaluations")


def test_more_pieces_than_the_cap_are_refused_before_building_anything():
    prm = paper_params()
    kp = hostile_keypoints(100_000, bound=0.3)
    kp[:, :3] += 0.5
    exc = bounded(refine, kp, None, prm)
    assert isinstance(exc, WorkCapExceeded) and isinstance(exc, ValueError) and exc.cap == "pieces"
    assert exc.need == 99_999 and exc.limit == prm.max_pieces
    # the wire's largest chunk (64 actions) fits
    bounded(refine, hostile_keypoints(64), None, prm, seconds=WORK_S)


def test_the_evaluation_cap_ends_a_solve_at_its_best_point_flagged():
    prm = paper_params(time_mode="free", waypoint_weight=1e7, max_evaluations=12)
    traj, res = bounded(refine, hostile_keypoints(), far_start(), prm)
    assert res.work_cap == "evaluations" and res.evaluations <= 12
    assert res.success and np.all(np.isfinite(traj.coeffs)) and not res.converged
    with pytest.raises(ValueError):
        paper_params(max_evaluations=0)


def test_lbfgs_stops_at_its_evaluation_limit():
    calls = []

    def fun(x):
        calls.append(1)
        return float(np.sum(np.cosh(x))), np.sinh(x)

    x, f, it, conv, msg = lbfgs(fun, np.full(5, 3.0), max_iter=1000, rel_tol=0.0, g_tol=0.0, max_eval=7)
    assert len(calls) <= 7 and msg == "evaluation limit" and not conv
    assert np.isfinite(f) and f <= 5 * np.cosh(3.0)


# ---------------------------------------------------------------------------- the service
@pytest.mark.parametrize("case", ["samples10", "start10", "start-10", "samples10_start10", "wide_pieces"])
def test_the_service_answers_hostile_chunks_in_bounded_work(case):
    svc = RefinerService(StackConfig(), {})
    acts = hostile_keypoints() if "samples" in case else np.tile(STILL, (16, 1))
    pva = far_start(-10.0 if case == "start-10" else 10.0) if "start" in case else None
    if case == "wide_pieces":
        svc.refine_params = dataclasses.replace(svc.refine_params, max_pieces=8)
    msg, outcome = bounded(svc.process, planned(acts, pva), None, seconds=WORK_S)
    assert np.all(np.isfinite(msg.samples))
    counted = {k: v for k, v in svc.counters.snapshot().items() if k.startswith("work_cap_")}
    if case == "wide_pieces":
        assert outcome == "work_cap" and msg.refine_failed and msg.trajectory is None
        assert counted == {"work_cap_pieces": 1}
        np.testing.assert_array_equal(msg.samples, planned(acts).actions)  # the keypoints, passed through
    else:
        assert outcome in ("ok", "bounds_violated", "failed", "unsendable")
        assert set(counted) <= {"work_cap_evaluations"}


def test_the_service_counts_a_solve_the_evaluation_cap_cut_short():
    svc = RefinerService(StackConfig(), {})
    svc.refine_params = dataclasses.replace(svc.refine_params, max_evaluations=3)
    msg, outcome = bounded(svc.process, planned(hostile_keypoints(16), far_start()), None)
    assert svc.counters.get("work_cap_evaluations") == 1
    assert outcome in ("ok", "bounds_violated", "unsendable") and np.all(np.isfinite(msg.samples))


def test_a_burst_of_hostile_chunks_leaves_no_state_behind():
    # the refiner keeps nothing per chunk: its only containers are the two lru caches (bounded)
    # and the order filter (one request's stamps, at most 64)
    svc = RefinerService(StackConfig(), {"keypoints": 64})
    rng = np.random.default_rng(1)

    def burst(n: int, first: int) -> None:
        for i in range(first, first + n):
            k = int(rng.integers(2, 65))
            svc.process(planned(hostile_keypoints(k, seed=i), far_start(float(rng.uniform(-10, 10))), rid=i), None)

    for k in range(2, 65):  # fill the caches of every chunk size (a single solve each)
        refine(hostile_keypoints(k), None, paper_params(time_mode="fixed"))
    burst(4, 0)
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    burst(24, 4)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 2e5, f"heap grew by {grown / 1e3:.0f} kB over 24 chunks"
    for cached in (minco._pattern, optimize._penalty_tables):
        info = cached.cache_info()
        assert info.maxsize is not None and info.currsize <= info.maxsize
