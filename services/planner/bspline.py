"""Uniform cubic B-splines: evaluation, derivatives, boundary control points and fitting.

Control points Q_0..Q_{N-1} (N >= 4), knot span ``dt``; the curve is defined on [0, (N-3) dt]
and segment k (t in [k dt, (k+1) dt]) uses Q_k..Q_{k+3}. Derivative control points are the
successive differences divided by ``dt`` (so the convex hull of V_i / A_i bounds the velocity /
acceleration of the curve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UniformBSpline", "boundary_control_points", "fit_bspline", "BASIS"]

# Power-basis matrix of the uniform cubic B-spline segment: p(s) = [1 s s^2 s^3] @ BASIS @ Q[k:k+4].
BASIS = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0


@dataclass
class UniformBSpline:
    ctrl: np.ndarray  # (N, 3)
    dt: float

    def __post_init__(self) -> None:
        self.ctrl = np.asarray(self.ctrl, dtype=np.float64)
        if self.ctrl.ndim != 2 or self.ctrl.shape[0] < 4:
            raise ValueError(f"ctrl must have shape (N>=4, D), got {self.ctrl.shape}")
        if not np.all(np.isfinite(self.ctrl)):
            raise ValueError("ctrl must be finite")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be positive, got {self.dt}")

    @property
    def duration(self) -> float:
        return (self.ctrl.shape[0] - 3) * self.dt

    def evaluate(self, t: np.ndarray | float, order: int = 0) -> np.ndarray:
        """Position (order 0) or its ``order``-th time derivative (<= 3) at times t; t is clamped to
        [0, duration]. Returns (M, D) for array t, (D,) for a scalar."""
        if order not in (0, 1, 2, 3):
            raise ValueError(f"order must be 0..3, got {order}")
        scalar = np.ndim(t) == 0
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), 0.0, self.duration)
        nseg = self.ctrl.shape[0] - 3
        u = tt / self.dt
        k = np.minimum(np.floor(u).astype(np.int64), nseg - 1)
        s = u - k
        one, z = np.ones_like(s), np.zeros_like(s)
        if order == 0:
            S = np.stack([one, s, s * s, s**3], axis=1)
        elif order == 1:
            S = np.stack([z, one, 2 * s, 3 * s * s], axis=1)
        elif order == 2:
            S = np.stack([z, z, 2 * one, 6 * s], axis=1)
        else:
            S = np.stack([z, z, z, 6 * one], axis=1)
        W = (S @ BASIS) / self.dt**order  # (M, 4) weights of Q_k..Q_{k+3}
        idx = k[:, None] + np.arange(4)[None, :]
        out = np.einsum("mj,mjd->md", W, self.ctrl[idx])
        return out[0] if scalar else out

    def derivative_ctrl(self, order: int = 1) -> np.ndarray:
        """Velocity (order 1) or acceleration (order 2) control points."""
        Q = self.ctrl
        for _ in range(order):
            Q = np.diff(Q, axis=0) / self.dt
        return Q

    def sample(self, step: float, include_end: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Times 0, step, 2 step, ... (<= duration, plus the end if ``include_end``) and positions."""
        if not (step > 0):
            raise ValueError(f"step must be positive, got {step}")
        n = int(np.floor(self.duration / step + 1e-9))
        t = step * np.arange(n + 1)
        if include_end and self.duration - t[-1] > 1e-9:
            t = np.append(t, self.duration)
        return t, self.evaluate(t)


def boundary_control_points(p: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """The three control points (3, D) that give position p, velocity v and acceleration a at a
    curve end (t = 0 uses them as Q_0..Q_2; the end uses them as Q_{N-3}..Q_{N-1}).

    From p = (Q0 + 4Q1 + Q2)/6, v = (Q2 - Q0)/(2dt), a = (Q0 - 2Q1 + Q2)/dt^2.
    """
    p, v, a = (np.asarray(x, dtype=np.float64) for x in (p, v, a))
    q1 = p - a * dt * dt / 6.0
    mid = q1 + 0.5 * a * dt * dt
    return np.stack([mid - v * dt, q1, mid + v * dt])


def fit_bspline(
    samples: np.ndarray,
    dt: float,
    v0: np.ndarray | None = None,
    a0: np.ndarray | None = None,
    v1: np.ndarray | None = None,
    a1: np.ndarray | None = None,
    hard_boundary: bool = True,
) -> UniformBSpline:
    """Fit K samples (K, D) taken at times 0, dt, ..., (K-1) dt with K+2 control points.

    The rows are those of EGO-Planner's parameterization: one (1, 4, 1)/6 position row per sample,
    plus start/end velocity rows (-1, 0, 1)/(2 dt) and acceleration rows (1, -2, 1)/dt^2.
    With ``hard_boundary`` the first/last sample and the boundary v/a are met exactly (the three
    control points at each end are solved in closed form and the interior is least squares),
    which the planner needs so the plan starts from the measured state. Otherwise all K+4 rows are
    solved together in the least-squares sense (the original formulation).
    """
    P = np.asarray(samples, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 2:
        raise ValueError(f"samples must have shape (K>=2, D), got {P.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt}")
    K, D = P.shape
    zero = np.zeros(D)
    v0 = zero if v0 is None else np.asarray(v0, float)
    a0 = zero if a0 is None else np.asarray(a0, float)
    v1 = zero if v1 is None else np.asarray(v1, float)
    a1 = zero if a1 is None else np.asarray(a1, float)
    N = K + 2
    if hard_boundary:
        Q = np.zeros((N, D))
        Q[:3] = boundary_control_points(P[0], v0, a0, dt)
        Q[-3:] = boundary_control_points(P[-1], v1, a1, dt)
        if N > 6:
            # Interior position rows k = 1..K-2 involve Q_k..Q_{k+2}; move the fixed ones to the rhs.
            A = np.zeros((K - 2, N))
            for r, k in enumerate(range(1, K - 1)):
                A[r, k : k + 3] = (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)
            free = np.arange(3, N - 3)
            fixed = np.r_[0:3, N - 3 : N]
            rhs = P[1 : K - 1] - A[:, fixed] @ Q[fixed]
            Q[free] = np.linalg.lstsq(A[:, free], rhs, rcond=None)[0]
        elif N < 6:
            raise ValueError(f"hard_boundary needs at least 4 samples, got {K}")
        return UniformBSpline(Q, dt)
    A = np.zeros((K + 4, N))
    b = np.zeros((K + 4, D))
    for k in range(K):
        A[k, k : k + 3] = (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)
        b[k] = P[k]
    A[K, 0:3] = (-1.0 / (2 * dt), 0.0, 1.0 / (2 * dt))
    A[K + 1, N - 3 : N] = (-1.0 / (2 * dt), 0.0, 1.0 / (2 * dt))
    A[K + 2, 0:3] = (1.0 / dt**2, -2.0 / dt**2, 1.0 / dt**2)
    A[K + 3, N - 3 : N] = (1.0 / dt**2, -2.0 / dt**2, 1.0 / dt**2)
    b[K], b[K + 1], b[K + 2], b[K + 3] = v0, v1, a0, a1
    Q = np.linalg.lstsq(A, b, rcond=None)[0]
    return UniformBSpline(Q, dt)
