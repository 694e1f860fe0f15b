"""MINCO s = 3: interpolation, continuity, optimality, energy and adjoint gradients."""

from __future__ import annotations

import numpy as np
import pytest

from common.trajectory import Trajectory
from services.refiner.minco import MincoS3, energy, energy_and_grad, energy_grad


def _problem(seed=0, n=5, d=3):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(3, d)), rng.normal(size=(n, d)), rng.uniform(0.5, 2.0, n), rng.normal(size=(2, d)))


def _traj(c, t):
    return Trajectory(t0=0.0, durations=t, coeffs=np.transpose(c, (0, 2, 1)))


def _snap_crackle_end(c, t):
    """Snap and crackle of each piece at its end, (N, D) each."""
    c4, c5 = c[:, 4], c[:, 5]
    return 24 * c4 + 120 * c5 * t[:, None], 120 * c5


@pytest.mark.parametrize("tail", ["free", "fixed"])
def test_waypoints_head_tail_and_c4_continuity(tail):
    head, q, t, tva = _problem(1)
    m = MincoS3(len(t), 3, tail)
    c = m.solve(head, q, t, tva)
    tr = _traj(c, t)
    knots = np.cumsum(t)
    np.testing.assert_allclose(tr.evaluate(knots), q, atol=1e-10)
    np.testing.assert_allclose(tr.evaluate_pva(0.0), head, atol=1e-12)
    # C⁴ at interior knots: orders 0..3 from the trajectory, snap from the coefficients.
    for order in range(4):
        left = np.stack([_traj(c[i : i + 1], t[i : i + 1]).evaluate(t[i], order) for i in range(len(t) - 1)])
        right = np.stack([_traj(c[i + 1 : i + 2], t[i + 1 : i + 2]).evaluate(0.0, order) for i in range(len(t) - 1)])
        np.testing.assert_allclose(left, right, atol=1e-8)
    snap_end, _ = _snap_crackle_end(c, t)
    np.testing.assert_allclose(snap_end[:-1], 24 * c[1:, 4], atol=1e-8)
    if tail == "fixed":
        np.testing.assert_allclose(tr.evaluate(knots[-1], 1), tva[0], atol=1e-9)
        np.testing.assert_allclose(tr.evaluate(knots[-1], 2), tva[1], atol=1e-9)
    else:  # natural conditions of a free end: jerk = snap = 0
        np.testing.assert_allclose(tr.evaluate(knots[-1], 3), 0.0, atol=1e-9)
        np.testing.assert_allclose(snap_end[-1], 0.0, atol=1e-9)


def test_free_tail_is_the_minimum_over_end_states():
    head, q, t, _ = _problem(2)
    free = MincoS3(len(t), 3, "free")
    e_free = energy(free.solve(head, q, t), t)
    fixed = MincoS3(len(t), 3, "fixed")
    rng = np.random.default_rng(0)
    for _ in range(10):
        e_fixed = energy(fixed.solve(head, q, t, rng.normal(size=(2, 3))), t)
        assert np.all(e_free <= e_fixed + 1e-9)
    # And its own end state reproduces it: the free solution is inside the fixed family.
    tr = _traj(free.coeffs, t)
    end_va = np.stack([tr.evaluate(t.sum(), 1), tr.evaluate(t.sum(), 2)])
    np.testing.assert_allclose(energy(fixed.solve(head, q, t, end_va), t), e_free, rtol=1e-9)


def _hermite5(p0, v0, a0, p1, v1, a1, t):
    """Quintic with the given end states over duration t, coefficients (6, D)."""
    dp = p1 - p0
    return np.stack(
        [
            p0,
            v0,
            0.5 * a0,
            (20 * dp - (8 * v1 + 12 * v0) * t - (3 * a0 - a1) * t**2) / (2 * t**3),
            (-30 * dp + (14 * v1 + 16 * v0) * t + (3 * a0 - 2 * a1) * t**2) / (2 * t**4),
            (12 * dp - 6 * (v1 + v0) * t - (a0 - a1) * t**2) / (2 * t**5),
        ]
    )


def test_minimum_jerk_beats_other_c2_interpolants():
    """Any C² quintic spline with the same head, tail and waypoints (junction v, a moved) has at
    least the MINCO energy."""
    head, q, t, tva = _problem(3)
    m = MincoS3(len(t), 3, "fixed")
    c = m.solve(head, q, t, tva)
    e0 = energy(c, t).sum()
    tr = _traj(c, t)
    knots = np.concatenate([[0.0], np.cumsum(t)])
    p = tr.evaluate(knots)
    v = tr.evaluate(knots, 1)
    a = tr.evaluate(knots, 2)
    # Rebuilding from the MINCO knot states reproduces it (checks the Hermite helper).
    same = np.stack([_hermite5(p[i], v[i], a[i], p[i + 1], v[i + 1], a[i + 1], t[i]) for i in range(len(t))])
    np.testing.assert_allclose(energy(same, t).sum(), e0, rtol=1e-9)
    rng = np.random.default_rng(1)
    for scale in (1e-3, 1e-1, 1.0):
        v2, a2 = v.copy(), a.copy()
        v2[1:-1] += scale * rng.normal(size=v2[1:-1].shape)
        a2[1:-1] += scale * rng.normal(size=a2[1:-1].shape)
        other = np.stack([_hermite5(p[i], v2[i], a2[i], p[i + 1], v2[i + 1], a2[i + 1], t[i]) for i in range(len(t))])
        assert energy(other, t).sum() > e0


def test_energy_closed_form_matches_quadrature():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(3, 6, 2))
    t = np.array([0.7, 1.3, 2.1])
    tr = _traj(c, t)
    ts = np.linspace(0, t.sum(), 200001)
    j = tr.evaluate(ts, 3)
    quad = np.trapezoid(j**2, ts, axis=0)
    np.testing.assert_allclose(energy(c, t), quad, rtol=1e-6)
    w = np.array([1.0, 0.3])
    e, gc, gt = energy_and_grad(c, t, w)
    assert e == pytest.approx(float(energy(c, t) @ w), rel=1e-12)
    gc2, gt2 = energy_grad(c, t, w)
    np.testing.assert_allclose(gc, gc2, rtol=1e-12)
    np.testing.assert_allclose(gt, gt2, rtol=1e-12)
    np.testing.assert_allclose(energy_and_grad(c, t, w, per_piece=True)[0].sum(), e, rtol=1e-12)


def test_energy_partials_match_finite_differences():
    rng = np.random.default_rng(5)
    c = rng.normal(size=(3, 6, 2))
    t = np.array([0.7, 1.3, 2.1])
    w = np.array([1.0, 0.5])
    gc, gt = energy_grad(c, t, w)
    h = 1e-6
    fd_c = np.zeros_like(c)
    for idx in np.ndindex(c.shape):
        cp, cm = c.copy(), c.copy()
        cp[idx] += h
        cm[idx] -= h
        fd_c[idx] = (energy(cp, t) @ w - energy(cm, t) @ w) / (2 * h)
    fd_t = np.array(
        [(energy(c, t + h * np.eye(3)[i]) @ w - energy(c, t - h * np.eye(3)[i]) @ w) / (2 * h) for i in range(3)]
    )
    np.testing.assert_allclose(gc, fd_c, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(gt, fd_t, rtol=1e-6)


@pytest.mark.parametrize("tail", ["free", "fixed"])
def test_adjoint_gradients_match_finite_differences(tail):
    head, q, t, tva = _problem(6, n=6, d=3)
    m = MincoS3(len(t), 3, tail)
    rng = np.random.default_rng(7)
    wc = rng.normal(size=(len(t), 6, 3))
    wt = rng.normal(size=len(t))

    def cost(q_, t_, head_):
        c = m.solve(head_, q_, t_, tva)
        return float(energy(c, t_).sum() + np.sum(wc * c) + 0.5 * np.sum(c**2) + wt @ t_**2)

    c = m.solve(head, q, t, tva)
    gc, gt = energy_grad(c, t)
    gq, g_t, g_head = m.propagate_grad(gc + wc + c, gt + 2 * wt * t)
    h = 1e-6
    fd_q = np.zeros_like(q)
    for idx in np.ndindex(q.shape):
        qp, qm = q.copy(), q.copy()
        qp[idx] += h
        qm[idx] -= h
        fd_q[idx] = (cost(qp, t, head) - cost(qm, t, head)) / (2 * h)
    fd_t = np.zeros_like(t)
    for i in range(len(t)):
        tp, tm = t.copy(), t.copy()
        tp[i] += h
        tm[i] -= h
        fd_t[i] = (cost(q, tp, head) - cost(q, tm, head)) / (2 * h)
    fd_h = np.zeros_like(head)
    for idx in np.ndindex(head.shape):
        hp, hm = head.copy(), head.copy()
        hp[idx] += h
        hm[idx] -= h
        fd_h[idx] = (cost(q, t, hp) - cost(q, t, hm)) / (2 * h)
    for got, fd in ((gq, fd_q), (g_t, fd_t), (g_head, fd_h)):
        rel = np.max(np.abs(got - fd)) / np.max(np.abs(fd))
        assert rel <= 1e-5


def test_bad_inputs_raise():
    head, q, t, tva = _problem(8)
    m = MincoS3(len(t), 3)
    with pytest.raises(ValueError, match="durations"):
        m.solve(head, q, np.r_[t[:-1], 0.0])
    with pytest.raises(ValueError, match="durations"):
        m.solve(head, q, np.r_[t[:-1], np.nan])
    with pytest.raises(ValueError, match="durations"):
        m.solve(head, q, t[:-1])
    with pytest.raises(ValueError, match="head"):
        m.solve(head[:2], q, t)
    with pytest.raises(ValueError, match="waypoints"):
        m.solve(head, q[:, :2], t)
    with pytest.raises(ValueError, match="tail"):
        MincoS3(3, 2, tail="loose")
    with pytest.raises(ValueError, match="n_pieces"):
        MincoS3(0, 2)
    with pytest.raises(ValueError, match="propagate_grad"):
        MincoS3(3, 2).propagate_grad(np.zeros((3, 6, 2)), np.zeros(3))
