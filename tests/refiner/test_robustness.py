"""The refiner never raises on finite input: bounded durations, rejected singular trial points,
a flagged fallback when no finite solution exists."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common.config import StackConfig
from services.refiner import optimize
from services.refiner.minco import MincoS3, SingularSystemError
from services.refiner.optimize import (
    bounded_time_map,
    bounded_time_map_inverse,
    check_bounds,
    duration_bounds,
    lbfgs,
    refine,
)
from tests.refiner.test_optimize import _chunk
from tests.refiner.test_server import planned
from tests.refiner import paper_params


DT = 0.1


def _too_fast_case():
    # 0.9 m/s along y from rest, at one step per keypoint: the chunk whose line search once
    # drove durations to 1e8 steps and raised out of refine()
    kp, head = _chunk(4, v=(0.65, 0.9, 0.0), start=(0.30, -0.35, 0.3), noise=0.0)
    head[1, :3] = 0.0
    return dict(kp=kp, head=head, params=paper_params(), durs=None)


@st.composite
def cases(draw):
    """Random chunks, start states (p, v, a), time modes, tails and waypoint kinds."""
    k = draw(st.integers(2, 17))
    dim = draw(st.sampled_from([3, 10]))
    params = paper_params(
        time_mode=draw(st.sampled_from(["free", "fixed_total", "fixed"])),
        tail=draw(st.sampled_from(["free", "stop"])),
        waypoint_weight=draw(st.sampled_from([None, 1e3, 1e7])),
    )
    step = draw(st.sampled_from([0.0, 0.005, 0.03, 0.1, 0.3]))  # m per step: still .. 3 m/s
    noise = draw(st.sampled_from([0.0, 0.002, 0.02]))
    v0 = draw(st.sampled_from([0.0, 0.03, 0.1, 0.5]))  # m/step: up to 5 m/s at the splice
    a0 = draw(st.sampled_from([0.0, 0.01, 0.05, 0.5]))  # m/step²: up to 50 m/s²
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kp = np.zeros((k, dim))
    p0 = rng.uniform([0.2, -0.5, 0.0], [0.85, 0.5, 0.65])  # mostly in the box, sometimes not
    walk = np.cumsum(rng.normal(size=(k, 3)) * step, axis=0) + noise * rng.normal(size=(k, 3))
    kp[:, :3] = p0 + walk - walk[0]
    head = np.zeros((3, dim))
    head[0, :3] = p0 + noise * rng.normal(size=3)
    head[1, :3] = v0 * rng.normal(size=3)
    head[2, :3] = a0 * rng.normal(size=3)
    if dim == 10:
        yaw = np.cumsum(rng.normal(size=k)) * 0.05
        kp[:, 3:9] = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw, np.sin(yaw), -np.cos(yaw), 0 * yaw], 1)
        kp[:, 9] = rng.integers(0, 2, size=k)
        head[0, 3:10] = kp[0, 3:10]
        head[1, 3:9] = 0.05 * rng.normal(size=6)
    durs = None
    if draw(st.booleans()):
        durs = rng.uniform(0.6, 4.0, size=k - 1)
    return dict(kp=kp, head=head, params=params, durs=durs)


def _sampled_excess(traj, params, n):
    """Largest SI excess of position (box, gripper range), velocity and acceleration at n + 1
    evenly spaced samples per piece, through Trajectory.evaluate (not the refiner's code)."""
    lo, hi, vmax, amax = params.limits(traj.dim)
    fr = np.linspace(0.0, 1.0, n + 1)
    ts = (
        traj.t0 + np.concatenate([[0.0], np.cumsum(traj.durations)])[:-1, None] + traj.durations[:, None] * fr
    ).ravel()
    p, v, a = (traj.evaluate(ts, o) for o in range(3))
    with np.errstate(invalid="ignore"):
        return (
            max(float(np.max(p - hi, initial=0.0)), float(np.max(lo - p, initial=0.0))),
            float(np.max(np.abs(v) - vmax, initial=0.0)) / DT,
            float(np.max(np.abs(a) - amax, initial=0.0)) / DT**2,
        )


def _check(case):
    kp, head, params, durs = case["kp"], case["head"], case["params"], case["durs"]
    traj, res = refine(kp, head, params=params, t0=5.0, init_durations=durs)  # never raises
    n = kp.shape[0] - 1
    assert traj.n_pieces == n and traj.t0 == 5.0
    assert np.all(np.isfinite(traj.coeffs)) and np.all(np.isfinite(traj.durations))
    assert np.all(np.isfinite(traj.sample_steps()))
    # the start state is exact whether refined or fallen back: chunks still join C²
    np.testing.assert_allclose(traj.evaluate_pva(5.0), head, rtol=1e-9, atol=1e-9)
    # durations within the stated bounds, and the bounds are the mode's
    lo, hi = res.duration_bounds
    assert np.all(traj.durations >= lo * (1 - 1e-12)) and np.all(traj.durations <= hi * (1 + 1e-12))
    given = np.full(n, params.init_duration) if durs is None else durs
    if params.time_mode == "free":
        assert (lo, hi) == duration_bounds(kp, params, head[0])
        assert params.min_duration == lo < hi <= params.max_duration_cap
    elif params.time_mode == "fixed_total":
        assert lo == params.min_duration
        assert traj.duration == pytest.approx(given.sum(), rel=1e-9)
    else:
        np.testing.assert_allclose(traj.durations, given, rtol=1e-12)
    # the flags tell the truth about the returned trajectory
    ex = check_bounds(traj, params)
    assert res.bounds_ok == all(v <= 1e-9 for v in ex.values())
    if res.success and res.bounds_ok:
        # the limits hold at the check's own samples, and between them up to what sampling
        # misses (an acceleration peak between two of 32 samples per piece: well under 2 %)
        ex_p, ex_v, ex_a = _sampled_excess(traj, params, params.check_samples)
        assert ex_p <= 1e-9 and ex_v <= 1e-9 and ex_a <= 1e-9
        ex_p, ex_v, ex_a = _sampled_excess(traj, params, 256)
        assert ex_p <= 1e-4 and ex_v <= 0.02 * params.vel_max and ex_a <= 0.02 * params.acc_max
        assert res.reason == ""
    else:
        assert res.reason  # failure or violated limits are flagged with a reason


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(case=cases())
@example(case=_too_fast_case())
def test_refine_never_raises_and_holds_bounds_or_flags(case):
    _check(case)


def test_the_too_fast_chunk_is_refined_within_bounds_and_limits():
    case = _too_fast_case()
    traj, res = refine(case["kp"], case["head"], paper_params())
    assert res.success and res.bounds_ok, res.reason
    t_min, t_max = res.duration_bounds
    assert t_min == 0.5 and t_max < 20.0  # bounded by what the chunk needs at the limits
    assert np.all((traj.durations >= t_min) & (traj.durations <= t_max))


@pytest.mark.parametrize("time_mode", ["free", "fixed_total", "fixed"])
def test_extreme_finite_input_gives_a_finite_result(time_mode):
    kp, head = _chunk(21)
    kp[:, :3] *= 1e6  # kilometres apart
    head[1, :3] = 1e3
    head[2, :3] = -1e3
    params = paper_params(time_mode=time_mode)
    durs = np.full(kp.shape[0] - 1, params.max_duration_cap)
    for d in (None, durs):
        traj, res = refine(kp, head, params=params, init_durations=d)
        assert np.all(np.isfinite(traj.coeffs))
        assert not res.bounds_ok and res.reason


def test_singular_trial_points_are_rejected_not_raised(monkeypatch):
    # Every solve with a piece over 1.3 steps is declared singular: the optimizer must step
    # around those points (a too-fast chunk wants longer pieces, so it meets them often).
    real = MincoS3.solve_rhs
    hits = []

    def solve_rhs(self, durations, b):
        if np.any(durations > 1.3):
            hits.append(1)
            raise SingularSystemError("durations: MINCO system is singular (test)")
        return real(self, durations, b)

    monkeypatch.setattr(MincoS3, "solve_rhs", solve_rhs)
    case = _too_fast_case()
    traj, res = refine(case["kp"], case["head"], paper_params())
    assert hits and res.success  # a finite solution was found among the non-singular points
    assert np.all(traj.durations <= 1.3)
    assert not res.bounds_ok and res.reason  # too short to meet the limits: flagged


def test_no_finite_solution_returns_the_flagged_fallback(monkeypatch):
    def solve_rhs(self, durations, b):
        raise SingularSystemError("durations: MINCO system is singular (test)")

    monkeypatch.setattr(MincoS3, "solve_rhs", solve_rhs)
    kp, head = _chunk(22)
    for params in (paper_params(), paper_params(time_mode="fixed", waypoint_weight=None)):
        traj, res = refine(kp, head, params=params, t0=3.0)
        assert not res.success and "fallback" in res.reason
        assert np.all(np.isfinite(traj.coeffs))
        np.testing.assert_allclose(traj.evaluate_pva(3.0), head, atol=1e-12)
        knots = 3.0 + np.cumsum(traj.durations)
        np.testing.assert_allclose(traj.evaluate(knots), kp[1:], atol=1e-9)  # through the keypoints


def test_service_passes_the_keypoints_through_when_refine_fails(monkeypatch):
    from services.refiner.server import RefinerService

    def solve_rhs(self, durations, b):
        raise SingularSystemError("durations: MINCO system is singular (test)")

    monkeypatch.setattr(MincoS3, "solve_rhs", solve_rhs)
    svc = RefinerService(StackConfig(), {})
    msg, outcome = svc.process(planned(9, 0), None)
    assert outcome == "failed" and msg.refine_failed and msg.trajectory is None
    np.testing.assert_array_equal(msg.samples, planned(9, 0).actions)


def test_lbfgs_steps_around_non_finite_points():
    # (x - 3)², undefined (inf cost) beyond 4 and with a NaN gradient beyond 2.6: the first
    # trial (x = 3, cost 0) passes Armijo, but a point without a gradient must not be accepted
    def fun(x):
        if x[0] > 4.0:
            return math.inf, np.full(1, np.nan)
        return float((x[0] - 3.0) ** 2), np.array([2.0 * (x[0] - 3.0) if x[0] <= 2.6 else np.nan])

    for x0 in (2.0, -5.0):
        x, f, _, _, _ = lbfgs(fun, np.array([x0]), max_iter=50, rel_tol=1e-12)
        fx, gx = fun(x)
        assert f == fx and np.all(np.isfinite(gx)) and x[0] <= 2.6
        assert f < fun(np.array([x0]))[0]


def test_bounded_time_map_is_c2_bounded_and_inverts():
    t_min, t_max = 0.5, 8.0
    tau = np.array([-1e200, -1e6, -30.0, -3.0, -0.5, 0.0, 0.5, 3.0, 30.0, 1e6, 1e200])
    t, dt = bounded_time_map(tau, t_min, t_max)
    assert np.all(np.isfinite(t)) and np.all((t >= t_min) & (t <= t_max))
    assert np.all(np.isfinite(dt)) and np.all(dt >= 0)
    mid = np.linspace(-3, 3, 13)
    t, dt = bounded_time_map(mid, t_min, t_max)
    assert np.all((t > t_min) & (t < t_max))
    np.testing.assert_allclose(bounded_time_map_inverse(t, t_min, t_max), mid, atol=1e-9)
    h = 1e-6
    fd = (bounded_time_map(mid + h, t_min, t_max)[0] - bounded_time_map(mid - h, t_min, t_max)[0]) / (2 * h)
    np.testing.assert_allclose(dt, fd, rtol=1e-6)
    # the second derivative is continuous at τ = 0, where φ switches branches
    d2 = [
        (bounded_time_map(np.array([x + h]), t_min, t_max)[1] - bounded_time_map(np.array([x - h]), t_min, t_max)[1])[0]
        / (2 * h)
        for x in (-1e-4, 1e-4)
    ]
    assert d2[0] == pytest.approx(d2[1], abs=1e-2)
    # near t_min it is GCOPTER's map shifted by t_min
    np.testing.assert_allclose(
        bounded_time_map(np.array([-3.0]), t_min, 1e9)[0], t_min + optimize.time_map(np.array([-3.0]))[0], rtol=1e-9
    )


def test_duration_bounds_follow_the_chunk_and_the_limits():
    params = paper_params()
    kp, head = _chunk(23, noise=0.0)
    assert duration_bounds(kp, params) == (0.5, params.max_duration)  # a slow chunk: the floor
    fast = kp.copy()
    fast[:, 1] = np.arange(kp.shape[0]) * 0.3  # 3 m/s along y
    t_min, t_max = duration_bounds(fast, params)
    need = max(15 / 8 * 0.3 / (0.6 * DT), math.sqrt(10 / math.sqrt(3) * 0.3 / (3.0 * DT**2)))
    assert t_max == pytest.approx(params.max_duration_slack * need)
    far = kp.copy()
    far[1:, 0] = 1e9
    assert duration_bounds(far, params)[1] == params.max_duration_cap
    with pytest.raises(ValueError, match="max_duration"):
        paper_params(max_duration=0.9)  # below init_duration
    with pytest.raises(ValueError, match="init_durations"):
        refine(kp, head, paper_params(), init_durations=np.full(kp.shape[0] - 1, 1e4))
