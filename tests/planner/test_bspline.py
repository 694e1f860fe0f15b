import numpy as np
import pytest

from services.planner.bspline import UniformBSpline, boundary_control_points, fit_bspline


def _basis_ref(t, Q, dt):
    """Cox-de Boor reference evaluation with knots u_i = (i - 3) dt."""
    n = Q.shape[0]
    knots = (np.arange(n + 4) - 3) * dt

    def N(i, p, u):
        if p == 0:
            return 1.0 if knots[i] <= u < knots[i + 1] else 0.0
        a = (u - knots[i]) / (knots[i + p] - knots[i]) * N(i, p - 1, u)
        b = (knots[i + p + 1] - u) / (knots[i + p + 1] - knots[i + 1]) * N(i + 1, p - 1, u)
        return a + b

    return sum(N(i, 3, t) * Q[i] for i in range(n))


def test_evaluate_matches_cox_de_boor():
    rng = np.random.default_rng(0)
    Q = rng.normal(size=(9, 3))
    sp = UniformBSpline(Q, 0.2)
    assert sp.duration == pytest.approx(1.2)
    for t in [0.0, 0.05, 0.2, 0.63, 1.19]:
        assert np.allclose(sp.evaluate(t), _basis_ref(t, Q, 0.2), atol=1e-12)


def test_derivatives_match_finite_differences():
    rng = np.random.default_rng(1)
    sp = UniformBSpline(rng.normal(size=(10, 3)), 0.15)
    t = np.linspace(0.01, sp.duration - 0.01, 37)
    h = 1e-6
    for order in (1, 2, 3):
        fd = (sp.evaluate(t + h, order - 1) - sp.evaluate(t - h, order - 1)) / (2 * h)
        assert np.allclose(sp.evaluate(t, order), fd, atol=1e-4 * max(1, np.abs(fd).max()))
    # Convex-hull bounds from the derivative control points.
    v = sp.evaluate(np.linspace(0, sp.duration, 500), 1)
    assert np.abs(v).max() <= np.abs(sp.derivative_ctrl(1)).max() + 1e-12


def test_boundary_control_points():
    p, v, a = np.array([0.1, 0.2, 0.3]), np.array([0.5, -0.2, 0.0]), np.array([1.0, 0.0, -2.0])
    Q = np.vstack([boundary_control_points(p, v, a, 0.1), np.ones((3, 3))])
    sp = UniformBSpline(Q, 0.1)
    assert np.allclose(sp.evaluate(0.0), p)
    assert np.allclose(sp.evaluate(0.0, 1), v)
    assert np.allclose(sp.evaluate(0.0, 2), a)


def test_fit_hard_boundary_exact_ends_and_close_interior():
    dt = 0.1
    t = dt * np.arange(15)
    X = np.stack([np.sin(t), np.cos(2 * t), t**2], axis=1)
    V = np.stack([np.cos(t), -2 * np.sin(2 * t), 2 * t], axis=1)
    A = np.stack([-np.sin(t), -4 * np.cos(2 * t), 2 + 0 * t], axis=1)
    sp = fit_bspline(X, dt, V[0], A[0], V[-1], A[-1])
    assert sp.ctrl.shape == (17, 3)
    assert np.allclose(sp.evaluate(0.0), X[0]) and np.allclose(sp.evaluate(sp.duration), X[-1])
    assert np.allclose(sp.evaluate(0.0, 1), V[0]) and np.allclose(sp.evaluate(sp.duration, 1), V[-1])
    assert np.allclose(sp.evaluate(0.0, 2), A[0]) and np.allclose(sp.evaluate(sp.duration, 2), A[-1])
    assert np.abs(sp.evaluate(t) - X).max() < 1e-3


def test_fit_least_squares_reproduces_cubic():
    # A cubic polynomial is exactly representable: the plain least-squares fit recovers it.
    dt = 0.2
    t = dt * np.arange(8)
    X = np.stack([t**3, t, 1 + 0 * t], axis=1)
    V = np.stack([3 * t**2, 1 + 0 * t, 0 * t], axis=1)
    A = np.stack([6 * t, 0 * t, 0 * t], axis=1)
    sp = fit_bspline(X, dt, V[0], A[0], V[-1], A[-1], hard_boundary=False)
    tt = np.linspace(0, sp.duration, 50)
    assert np.allclose(sp.evaluate(tt), np.stack([tt**3, tt, 1 + 0 * tt], 1), atol=1e-9)


def test_bad_input():
    with pytest.raises(ValueError, match="ctrl"):
        UniformBSpline(np.zeros((3, 3)), 0.1)
    with pytest.raises(ValueError, match="dt"):
        UniformBSpline(np.zeros((5, 3)), 0.0)
    with pytest.raises(ValueError, match="order"):
        UniformBSpline(np.zeros((5, 3)), 0.1).evaluate(0.0, 4)
    with pytest.raises(ValueError, match="samples"):
        fit_bspline(np.zeros((1, 3)), 0.1)
