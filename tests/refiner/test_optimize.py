"""Chunk refinement (eq. 12): waypoints, splice continuity, bounds, gradients, smoothness, errors."""

from __future__ import annotations

import numpy as np
import pytest

from common.trajectory import Trajectory
from services.refiner.minco import energy
from services.refiner.optimize import _Problem, check_bounds, refine, time_map, time_map_inverse
from tests.refiner import paper_params


DT = 0.1


def _chunk(seed=0, v=(0.3, 0.1, -0.05), start=(0.45, -0.1, 0.3), k=8, noise=0.002, rot=True):
    """Keypoints (k, 10) moving at ``v`` m/s, with noise, and a matching start state."""
    rng = np.random.default_rng(seed)
    steps = np.arange(k)[:, None]
    kp = np.zeros((k, 10))
    kp[:, :3] = np.asarray(start) + np.asarray(v) * DT * steps + noise * rng.normal(size=(k, 3))
    yaw = 0.02 * steps[:, 0] if rot else np.zeros(k)
    kp[:, 3:9] = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw, np.sin(yaw), -np.cos(yaw), 0 * yaw], 1)
    kp[:, 9] = 1.0
    head = np.zeros((3, 10))
    head[0] = kp[0]
    head[0, :3] = start
    head[1, :3] = np.asarray(v) * DT
    head[1, 3:9] = kp[1, 3:9] - kp[0, 3:9]
    return kp, head


def _knot_times(traj):
    return traj.t0 + np.cumsum(traj.durations)


def _dense_limits(traj, n=200):
    ts = np.linspace(traj.t0, traj.t_end, n * traj.n_pieces + 1)
    p, v, a = (traj.evaluate(ts, o) for o in range(3))
    return p, v / DT, a / DT**2


def test_hard_waypoints_met():
    kp, head = _chunk(1)
    traj, res = refine(kp, head, paper_params(), t0=12.0)
    assert res.success and res.bounds_ok, res.reason
    assert traj.t0 == 12.0 and traj.n_pieces == 7 and traj.dim == 10
    np.testing.assert_allclose(traj.evaluate(_knot_times(traj)), kp[1:], atol=1e-6)
    np.testing.assert_allclose(traj.evaluate(12.0), head[0], atol=1e-12)


@pytest.mark.parametrize(
    "params",
    [
        paper_params(),
        paper_params(waypoint_weight=1e3),
        paper_params(time_mode="fixed_total"),
        paper_params(time_mode="fixed"),
        paper_params(tail="stop"),
    ],
)
def test_c2_continuity_at_the_splice(params):
    kp1, head1 = _chunk(2)
    prev, _ = refine(kp1, head1, params=params, t0=0.0)
    splice = 4.0  # the next chunk takes effect at step 4 of the committed trajectory
    start = prev.evaluate_pva(splice)
    kp2, _ = _chunk(3, start=tuple(start[0, :3]))
    kp2[0] = start[0] + 0.01  # a policy chunk disagrees with the committed state at the splice
    new, res = refine(kp2, start, params=params, t0=splice)
    assert res.success
    for order in range(3):
        np.testing.assert_allclose(new.evaluate(splice, order), prev.evaluate(splice, order), atol=1e-9)
    assert res.start_gap == pytest.approx(np.sqrt(3) * 0.01, rel=1e-6)


def test_too_fast_chunk_is_slowed_into_the_limits():
    # 0.9 m/s along y at 10 Hz: over the 0.6 m/s limit if kept at one step per keypoint.
    kp, head = _chunk(4, v=(0.65, 0.9, 0.0), start=(0.30, -0.35, 0.3), noise=0.0)
    head[1, :3] = 0.0  # starting at rest
    p_raw = Trajectory.from_keypoints(0.0, kp, "linear")
    assert np.max(np.abs(p_raw.evaluate(0.5, 1)[:3])) / DT > 0.6
    traj, res = refine(kp, head, paper_params())
    assert res.bounds_ok and res.success, res.reason
    assert traj.duration > 7.0 * 0.9 / 0.6  # at least the time the limit forces
    params = paper_params()
    lo, hi = np.array(params.pos_lo), np.array(params.pos_hi)
    p, v, a = _dense_limits(traj)
    assert np.all(np.abs(v[:, :3]) <= 0.6 + 1e-9)
    assert np.all(np.abs(a[:, :3]) <= 3.0 + 1e-9)
    assert np.all((p[:, :3] >= lo - 1e-9) & (p[:, :3] <= hi + 1e-9))
    assert np.all((p[:, 9] >= -1e-9) & (p[:, 9] <= 1 + 1e-9))


@pytest.mark.parametrize("gap", [0.0, 0.05, 0.135])
def test_chunk_behind_its_keypoints_costs_bounded_work(gap):
    # As the running stack produces them: the executor ran out of plan and holds at rest, the
    # chunk's keypoints start ``gap`` ahead and move at ~90 % of v_max, one step per piece, soft
    # waypoints (the service's configuration). No solution meets the limits, and the limit
    # penalty is far stiffer than the preconditioner's energy-only estimate; unscaled, each of
    # the 60 iterations bisected ~10 times (350-520 evaluations, about a second per chunk).
    k = 13
    kp = np.zeros((k, 10))
    kp[:, 0] = 0.40 + gap + 0.054 * np.arange(k)
    kp[:, 1] = 0.3 * 0.054 * np.arange(k)
    kp[:, 2] = 0.20
    kp[:, 3] = kp[:, 7] = kp[:, 9] = 1.0
    head = np.zeros((3, 10))
    head[0] = kp[0]
    head[0, :2] = (0.40, 0.0)
    params = paper_params(time_mode="fixed", waypoint_weight=1e7)
    traj, res = refine(kp, head, params, t0=5.0)
    assert res.success, res.reason
    assert res.evaluations <= 150, res.evaluations
    np.testing.assert_array_equal(traj.durations, np.ones(k - 1))
    for order in range(3):
        np.testing.assert_allclose(traj.evaluate(5.0, order), head[order], atol=1e-9)
    assert np.all(np.isfinite(traj.sample_steps()))


def test_overshooting_box_is_pulled_back():
    # Keypoints that rise to a plateau just under the box top: the spline through them overshoots
    # the plateau, and only the time allocation can take the overshoot away.
    kp, head = _chunk(5, noise=0.0, rot=False, v=(0.2, 0.0, 0.0))
    z = np.array([0.54, 0.57, 0.59, 0.599, 0.599, 0.599, 0.59, 0.57])
    kp[:, 2] = z
    head[0, 2] = z[0]
    head[1, 2] = 0.04
    box = dict(pos_hi=(0.80, 0.45, 0.5991), pos_margin=2e-4)
    t_free, r_free = refine(kp, head, params=paper_params(lambda_penalty=1e-12, penalty_retries=0, **box))
    p_free, _, _ = _dense_limits(t_free)
    assert p_free[:, 2].max() > 0.5991 + 1e-4  # without the penalty it leaves the box
    assert not r_free.bounds_ok and r_free.max_excess["position"] > 1e-4
    traj, res = refine(kp, head, params=paper_params(**box))
    assert res.bounds_ok, res.reason
    p, _, _ = _dense_limits(traj)
    assert p[:, 2].max() <= 0.5991 + 1e-9
    np.testing.assert_allclose(traj.evaluate(_knot_times(traj)), kp[1:], atol=1e-6)


def test_keypoint_outside_the_box_is_flagged_infeasible():
    kp, head = _chunk(6)
    kp[4, 1] = 0.55  # workspace y <= 0.45
    traj, res = refine(kp, head, paper_params())
    assert not res.bounds_ok
    assert "keypoints [4]" in res.reason
    assert res.max_excess["position"] > 0.09
    np.testing.assert_allclose(traj.evaluate(_knot_times(traj)), kp[1:], atol=1e-6)  # still hard
    # Soft waypoints may move it back inside.
    traj_s, res_s = refine(kp, head, params=paper_params(waypoint_weight=10.0))
    assert res_s.bounds_ok, res_s.reason


def test_start_state_over_the_limit_is_flagged():
    kp, head = _chunk(7)
    head[1, 0] = 0.09  # 0.9 m/s at the splice
    _, res = refine(kp, head, paper_params())
    assert not res.bounds_ok
    assert "start velocity" in res.reason


def _fd_check(params, seed):
    kp, head = _chunk(seed)
    kp[3, 0] += 0.04  # a kink so that penalties are active at some x
    prob = _Problem(kp, head, params)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=prob.n) * 0.3 - 1.0
    if prob.soft:
        x = np.concatenate([x, (prob.q_fixed + 0.002 * rng.normal(size=prob.q_fixed.shape)).ravel()])
    _, g = prob.fun(x)
    fd = np.zeros_like(x)
    h = 1e-6
    for i in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd[i] = (prob.fun(xp)[0] - prob.fun(xm)[0]) / (2 * h)
    return g, fd


@pytest.mark.parametrize(
    "params",
    [
        paper_params(),
        paper_params(time_mode="fixed_total"),
        paper_params(tail="stop"),
        paper_params(waypoint_weight=100.0),
    ],
    ids=["free", "fixed_total", "stop", "soft"],
)
def test_objective_gradient_matches_finite_differences(params):
    g, fd = _fd_check(params, 8)
    n = 7
    # Durations (τ) and, in soft mode, waypoints separately.
    assert np.max(np.abs(g[:n] - fd[:n])) / np.max(np.abs(fd[:n])) <= 1e-5
    if g.size > n:
        assert np.max(np.abs(g[n:] - fd[n:])) / np.max(np.abs(fd[n:])) <= 1e-5


def test_penalty_term_is_active_in_the_gradient_check():
    kp, head = _chunk(8)
    kp[3, 0] += 0.04
    prob = _Problem(kp, head, paper_params())
    x = np.random.default_rng(8).normal(size=prob.n) * 0.3 - 1.0
    t, _, _ = prob.unpack(x)
    c = prob.minco.solve_rhs(t, prob.b_fixed)
    cost, gc, _ = prob.penalty(c[:, :, prob.pd], t)
    assert cost > 0 and gc is not None


def test_time_map_is_c2_and_inverts():
    tau = np.linspace(-3, 3, 13)
    t, dt = time_map(tau)
    assert np.all(t > 0)
    np.testing.assert_allclose(time_map_inverse(t), tau, atol=1e-12)
    h = 1e-6
    for x0 in (-1e-3, 0.0, 1e-3):
        d2 = (time_map(np.array([x0 + h]))[1] - time_map(np.array([x0 - h]))[1]) / (2 * h)
        assert d2[0] == pytest.approx(1.0, abs=1e-2)  # second derivative ~1 on both sides of 0
    np.testing.assert_allclose(time_map(np.zeros(1))[0], 1.0)
    np.testing.assert_allclose(time_map(np.zeros(1))[1], 1.0)


def _cubic_clamped_natural(knot_t, y, v0):
    """C² cubic spline through y at knot_t with start velocity v0 and zero end acceleration."""
    n = len(knot_t) - 1
    d = y.shape[1]
    h = np.diff(knot_t)
    coeffs = np.zeros((n, d, 6))
    for k in range(d):
        a = np.zeros((4 * n, 4 * n))
        b = np.zeros(4 * n)
        r = 0
        for i in range(n):
            a[r, 4 * i] = 1
            b[r] = y[i, k]
            r += 1
            a[r, 4 * i : 4 * i + 4] = h[i] ** np.arange(4)
            b[r] = y[i + 1, k]
            r += 1
        for i in range(n - 1):
            a[r, 4 * i : 4 * i + 4] = [0, 1, 2 * h[i], 3 * h[i] ** 2]
            a[r, 4 * i + 5] = -1
            r += 1
            a[r, 4 * i : 4 * i + 4] = [0, 0, 2, 6 * h[i]]
            a[r, 4 * i + 6] = -2
            r += 1
        a[r, 1] = 1
        b[r] = v0[k]
        r += 1
        a[r, 4 * (n - 1) : 4 * n] = [0, 0, 2, 6 * h[-1]]
        r += 1
        sol = np.linalg.solve(a, b).reshape(n, 4)
        coeffs[:, k, :4] = sol
    return Trajectory(t0=0.0, durations=h, coeffs=coeffs)


@pytest.mark.parametrize("seed", [9, 10, 11])
def test_refined_jerk_at_most_cubic_interpolation(seed):
    kp, head = _chunk(seed, rot=False)
    traj, res = refine(kp, head, paper_params())
    assert res.bounds_ok
    # Fair comparison: same keypoints (the first replaced by the start position, as refine does),
    # same start p and v, same total duration, uniform knots.
    y = kp.copy()
    y[0] = head[0]
    knots = np.linspace(0.0, traj.duration, len(kp))
    cubic = _cubic_clamped_natural(knots, y, head[1])
    np.testing.assert_allclose(cubic.evaluate(knots), y, atol=1e-9)
    np.testing.assert_allclose(cubic.evaluate(0.0, 1), head[1], atol=1e-9)
    isj_ref = energy(np.transpose(traj.coeffs, (0, 2, 1)), traj.durations)[:3].sum() / DT**5
    isj_cub = energy(np.transpose(cubic.coeffs, (0, 2, 1)), cubic.durations)[:3].sum() / DT**5
    assert isj_ref <= isj_cub

    # Finite-difference ISJ at 100 Hz (the metric's definition) agrees in direction.
    def fd_isj(tr):
        p = tr.sample(100.0, DT)[:, :3]
        j = np.diff(p, 3, axis=0) / 0.01**3
        return float(np.sum(j**2) * 0.01)

    assert fd_isj(traj) <= fd_isj(cubic)


def test_soft_waypoints_trade_accuracy_for_smoothness():
    kp, head = _chunk(12, noise=0.004, rot=False)
    hard, _ = refine(kp, head, params=paper_params(time_mode="fixed_total"))
    soft, res = refine(kp, head, params=paper_params(time_mode="fixed_total", waypoint_weight=1e3))
    stiff, _ = refine(kp, head, params=paper_params(time_mode="fixed_total", waypoint_weight=1e9))
    assert res.success
    e = lambda tr: energy(np.transpose(tr.coeffs, (0, 2, 1)), tr.durations)[:3].sum()  # noqa: E731
    assert e(soft) < 0.9 * e(hard)
    dev = np.abs(soft.evaluate(_knot_times(soft))[:, :3] - kp[1:, :3]).max()
    assert 1e-5 < dev < 0.02
    dev_stiff = np.abs(stiff.evaluate(_knot_times(stiff))[:, :3] - kp[1:, :3]).max()
    assert dev_stiff < 0.05 * dev  # w -> inf recovers the hard waypoints


def test_fixed_total_keeps_the_chunk_duration_and_stop_tail_stops():
    kp, head = _chunk(13)
    traj, res = refine(kp, head, params=paper_params(time_mode="fixed_total"))
    assert traj.duration == pytest.approx(7.0, abs=1e-9)
    assert np.all(traj.durations >= 0.5)
    traj2, _ = refine(kp, head, params=paper_params(tail="stop"))
    np.testing.assert_allclose(traj2.evaluate(traj2.t_end, 1), 0.0, atol=1e-9)
    np.testing.assert_allclose(traj2.evaluate(traj2.t_end, 2), 0.0, atol=1e-9)


def test_fixed_time_keeps_every_keypoint_on_its_step():
    kp, head = _chunk(15, noise=0.004)
    kp[:, 9] = [1, 1, 1, 0, 0, 0, 0, 0]
    traj, res = refine(kp, head, params=paper_params(time_mode="fixed"), t0=20.0)
    assert res.success and res.iterations == 0
    np.testing.assert_allclose(traj.durations, 1.0)
    # the action for step 20 + k is where the trajectory is at step 20 + k, gripper included
    np.testing.assert_allclose(traj.evaluate(20.0 + np.arange(1, 8)), kp[1:], atol=1e-9)
    # retiming moves where the arm is at each step; fixed time does not
    moved, _ = refine(kp, head, params=paper_params(time_mode="fixed_total"), t0=20.0)
    assert np.abs(moved.evaluate(20.0 + np.arange(1, 8))[:, :3] - kp[1:, :3]).max() > 1e-4
    # soft waypoints with fixed durations optimize the waypoints only
    soft, res_s = refine(kp, head, params=paper_params(time_mode="fixed", waypoint_weight=1e3), t0=20.0)
    assert res_s.success and res_s.iterations > 0
    np.testing.assert_allclose(soft.durations, 1.0)
    with pytest.raises(ValueError, match="time_mode"):
        paper_params(time_mode="retimed")


def test_gripper_step_stays_in_range():
    kp, head = _chunk(14)
    kp[:, 9] = [1, 1, 1, 0, 0, 0, 0, 0]
    traj, res = refine(kp, head, paper_params())
    assert res.bounds_ok, res.reason
    p, _, _ = _dense_limits(traj)
    assert p[:, 9].min() >= 0.0 and p[:, 9].max() <= 1.0
    np.testing.assert_allclose(traj.evaluate(_knot_times(traj))[:, 9], kp[1:, 9], atol=1e-12)
    # Put into MINCO like the other dims, the C⁴ spline overshoots the range.
    traj_m, res_m = refine(
        kp, head, params=paper_params(gripper_rest_to_rest=False, penalty_retries=0, lambda_penalty=1e-9)
    )
    pm, _, _ = _dense_limits(traj_m)
    assert pm[:, 9].min() < 0.0 or pm[:, 9].max() > 1.0


def test_repeated_keypoints_give_a_valid_pause():
    kp, head = _chunk(15, noise=0.0)
    kp[:] = kp[0]  # a robot that holds still
    head[1:] = 0.0
    head[0] = kp[0]
    traj, res = refine(kp, head, paper_params())
    assert res.success and res.bounds_ok
    assert np.all(np.isfinite(traj.coeffs))
    assert np.all(traj.durations >= paper_params().min_duration - 1e-12)
    ts = np.linspace(traj.t0, traj.t_end, 50)
    np.testing.assert_allclose(traj.evaluate(ts), np.repeat(kp[:1], 50, axis=0), atol=1e-12)
    # A pause in the middle of a motion: repeated keypoints 3 and 4.
    kp2, head2 = _chunk(16)
    kp2[4] = kp2[3]
    traj2, res2 = refine(kp2, head2, paper_params())
    assert res2.success and res2.bounds_ok
    np.testing.assert_allclose(traj2.evaluate(_knot_times(traj2)), kp2[1:], atol=1e-6)


def test_deterministic():
    kp, head = _chunk(17)
    a, ra = refine(kp, head, paper_params())
    b, rb = refine(kp, head, paper_params())
    assert a == b and ra.cost == rb.cost


def test_check_bounds_reports_si_excess():
    traj = Trajectory(
        t0=0.0,
        durations=np.ones(1),
        coeffs=np.array([[[0.5, 0.08, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [0.3, 0, 0, 0, 0, 0]]]),
    )
    ex = check_bounds(traj, paper_params())
    assert ex["velocity"] == pytest.approx(0.2, rel=1e-9)  # 0.08 m/step = 0.8 m/s
    assert ex["position"] == 0.0 and ex["acceleration"] == 0.0


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(keypoints=np.full((8, 10), np.nan)), "keypoints"),
        (dict(keypoints=np.zeros(10)), "keypoints"),
        (dict(keypoints=np.zeros((1, 10))), "keypoints"),
        (dict(start_pva=np.zeros((2, 10))), "start_pva"),
        (dict(start_pva=np.full((3, 10), np.inf)), "start_pva"),
        (dict(init_durations=np.r_[np.ones(6), 0.0]), "init_durations"),
        (dict(init_durations=-np.ones(7)), "init_durations"),
        (dict(init_durations=np.r_[np.ones(6), np.nan]), "init_durations"),
        (dict(init_durations=np.ones(6)), "init_durations"),
        (dict(t0=float("nan")), "t0"),
        (dict(params="fast"), "params"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(kwargs, name):
    kp, head = _chunk(18)
    args = dict(keypoints=kp, start_pva=head)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        refine(**args)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(init_duration=0.0), "init_duration"),
        (dict(min_duration=0.0), "min_duration"),
        (dict(min_duration=float("nan")), "min_duration"),
        (dict(vel_max=-1.0), "vel_max"),
        (dict(tail="loose"), "tail"),
        (dict(time_mode="scaled"), "time_mode"),
        (dict(waypoint_weight=0.0), "waypoint_weight"),
        (dict(kappa=0), "kappa"),
        (dict(pos_lo=(0.8, 0.0, 0.0)), "pos_lo"),
        (dict(energy_weights=(1.0, -1.0)), "energy_weights"),
    ],
)
def test_bad_params_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        paper_params(**kwargs)


def test_energy_weights_length_checked():
    kp, head = _chunk(19)
    with pytest.raises(ValueError, match="energy_weights"):
        refine(kp, head, params=paper_params(energy_weights=(1.0, 1.0)))


def test_position_only_chunks():
    kp, head = _chunk(20)
    traj, res = refine(kp[:, :3], head[:, :3], paper_params(), t0=3.0)
    assert traj.dim == 3 and res.success and res.bounds_ok
    np.testing.assert_allclose(traj.evaluate(_knot_times(traj)), kp[1:, :3], atol=1e-6)
    np.testing.assert_allclose(traj.evaluate_pva(3.0), head[:, :3], atol=1e-12)
