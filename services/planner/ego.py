"""EGO-Planner-style B-spline optimization toward the predicted goal (paper §III-D).

Pipeline of :func:`plan`:

1. Initial trajectory: a minimum-jerk quintic from the start state (p, v, a) to the goal at rest,
   with a duration sized to the limits, sampled at the control spacing and fitted to a uniform
   cubic B-spline whose three end control points at each side encode the boundary states exactly.
   It may go through obstacles (EGO does not need a collision-free initialization).
2. {p, v} pairs: for every run of control-polygon segments closer than r_ee + s_m to an obstacle,
   A* on the inflated grid gives a guide path; each control point inside the run gets a direction
   v toward where the guide path crosses its normal plane and an anchor p on the obstacle surface
   along that ray (EGO-Planner's ``initControlPoints``).
3. L-BFGS (scipy L-BFGS-B, analytic gradients) on lambda_s J_s + lambda_c J_c + lambda_f J_f
   (+ a workspace-box hinge) over the free control points.
   From a moving start, pairs of the first free control points (``_EARLY`` after the three
   fixed by the start state) take the local distance gradient as direction instead: these
   points follow its momentum, and a guide-path direction (sideways round the obstacle) can ask
   for more acceleration than the limits give, where moving straight away from the surface
   (braking included) is open.
4. Rebound: the optimized curve is sampled finely against the exact distance field; new collisions
   add pairs (only where the existing pairs are already satisfied, i.e. a new obstacle), otherwise
   lambda_c doubles; warm restart. Limit violations trigger time re-allocation (knot span scaled by
   EGO's ratio, boundary states re-imposed) and a warm restart.

A moving start whose plan fails (collision, limits, workspace) is planned once more from an
initial trajectory that first brakes to rest near the start (``_brake_then_go``), within the same
CPU budget. A goal inside the clearance is moved out by :func:`push_out` (gradient steps, then
the nearest point of a lattice where the steps zig-zag between obstacles).

Costs follow the EGO-Planner code (notes Part A): J_s is the squared unscaled third difference of
the control points, J_f a per-axis quadratic hinge on velocity/acceleration control points, J_c the
paper's C^2 penalty phi summed over pairs with s_f = r_ee + s_m (+ a small extra margin because the
pairs' planes only approximate curved surfaces).

Bounded work: the rounds, L-BFGS iterations (each with at most scipy's 20 line-search
evaluations) and A* expansions are capped by :class:`EgoParams`; the clearance checks by the
scene's ``max_check_samples``; and the whole plan by ``max_plan_cpu_s``. A start outside the
workspace fails at once with "workspace" (the final check refuses such a curve anyway). A plan
that would exceed a cap fails with reason "work_cap" and the cap's name in ``info["work_cap"]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from common.config import DEFAULT_LIMITS, DEFAULT_TIMING
from services.planner.astar import SNAP_RADIUS, AStarParams, astar_world
from services.planner.bspline import UniformBSpline, fit_bspline
from services.planner.collision import Scene, WorkCapExceeded

__all__ = [
    "Limits",
    "EgoParams",
    "Pairs",
    "PlanResult",
    "plan",
    "phi",
    "smoothness_cost",
    "feasibility_cost",
    "collision_cost",
    "bounds_cost",
    "check_trajectory",
]


@dataclass(frozen=True)
class Limits:
    """Per-axis end-effector limits (m/s, m/s²): the stack's ``limits.v_max`` and ``a_max``."""

    v_max: float = DEFAULT_LIMITS.v_max
    a_max: float = DEFAULT_LIMITS.a_max

    def __post_init__(self) -> None:
        for n in ("v_max", "a_max"):
            v = getattr(self, n)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be positive, got {v}")


@dataclass(frozen=True)
class EgoParams:
    lambda_s: float = 1.0
    lambda_c: float = 2.0e4
    lambda_f: float = 50.0
    lambda_b: float = 1.0e3
    clearance_extra: float = 0.01  # added to s_f = r_ee + s_m inside the collision cost
    ctrl_dt: float = 0.1  # target knot span (s)
    min_segments: int = 6
    max_segments: int = 24  # keeps the number of control points modest
    limit_margin: float = 0.92  # the cost aims at this fraction of the limits
    time_margin: float = 0.75  # initial duration sized to this fraction of the limits
    max_rounds: int = 8  # optimize / re-check rounds (rebound + re-timing)
    max_retime: int = 4
    lbfgs_maxiter: int = 150
    lbfgs_maxcor: int = 16
    lbfgs_ftol: float = 1e-6
    lbfgs_gtol: float = 1e-7
    check_step: float = 0.004  # spatial step (m) of the fine clearance check
    out_dt: float = DEFAULT_TIMING.dt  # output sampling period (s): the action period
    limit_tol: float = 1e-3  # relative tolerance on limits in the final check
    astar: AStarParams = field(default_factory=lambda: AStarParams(max_expansions=6000, heuristic_weight=1.5))
    snap_radius: int = SNAP_RADIUS  # A* endpoints in occupied cells move to a free cell this close
    #: a goal closer to an obstacle than the clearance (a grasp next to it) is moved out along
    #: the distance gradient by at most this much; the policy covers the rest after the hand-back
    goal_push_max: float = 0.05
    #: CPU-time budget of one plan (s, the planning thread's: other processes' load does not
    #: count), checked between rounds and inside A*; None: none. A backstop for what the
    #: iteration caps allow (8 rounds x 150 L-BFGS iterations x 20 evaluations): plans take
    #: ~20 ms CPU median, the test's plan through a wall 0.26 s (0.85 s with a multi-threaded
    #: BLAS on 2 busy cores), and a plan much later than the chunk's horizon (T_p steps,
    #: 1.6 s) is of no use
    max_plan_cpu_s: float | None = 3.0
    #: wall-clock budget of one plan (s), checked where the CPU budget is; None: none. The
    #: planner service sets it per chunk on the realtime clock from the request's time budget
    #: (``PlannerParams.budget_reserve_ms``): under load a failing plan took 0.3-0.7 s of wall
    #: time, and answers that late left the executor without a plan (reports/reliability.md)
    max_plan_wall_s: float | None = None

    def __post_init__(self) -> None:
        for n in ("lambda_s", "lambda_c", "lambda_f", "lambda_b", "ctrl_dt", "check_step", "out_dt"):
            v = getattr(self, n)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be positive, got {v}")
        if not (3 <= self.min_segments <= self.max_segments):
            raise ValueError("need 3 <= min_segments <= max_segments")
        if not (0 < self.limit_margin <= 1 and 0 < self.time_margin <= 1):
            raise ValueError("limit_margin and time_margin must be in (0, 1]")
        if self.max_rounds < 1:
            raise ValueError("max_rounds must be >= 1")
        for n in ("max_plan_cpu_s", "max_plan_wall_s"):
            v = getattr(self, n)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be positive or None, got {v}")


@dataclass
class Pairs:
    """{p, v} anchor/direction pairs, one row per pair, attached to control point ``idx``."""

    idx: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    p: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    v: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __len__(self) -> int:
        return int(self.idx.shape[0])

    def extend(self, idx: np.ndarray, p: np.ndarray, v: np.ndarray) -> None:
        self.idx = np.concatenate([self.idx, np.asarray(idx, dtype=np.int64)])
        self.p = np.concatenate([self.p, np.asarray(p, float).reshape(-1, 3)])
        self.v = np.concatenate([self.v, np.asarray(v, float).reshape(-1, 3)])


@dataclass
class PlanResult:
    """Output of :func:`plan`. ``positions[k]`` is the planned position at ``times[k] = k * out_dt``."""

    success: bool
    # "ok" | "goal_blocked" | "start_in_collision" | "no_path" | "astar_budget" | "collision"
    # | "limits" | "workspace" | "work_cap" (the cap's name in info["work_cap"])
    reason: str
    positions: np.ndarray  # (K, 3)
    times: np.ndarray  # (K,)
    spline: UniformBSpline | None
    start: np.ndarray
    goal: np.ndarray
    min_clearance: float = float("nan")
    max_vel_ratio: float = float("nan")  # max |v| / v_max over the finely sampled curve
    max_acc_ratio: float = float("nan")
    rounds: int = 0
    n_pairs: int = 0
    n_evals: int = 0
    goal_clipped: bool = False
    info: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return 0.0 if self.spline is None else self.spline.duration

    def _eval(self, t: np.ndarray | float, order: int) -> np.ndarray:
        if self.spline is None:
            raise ValueError("plan has no trajectory")
        return self.spline.evaluate(t, order)  # clamps t; the plan ends at rest at the goal

    def position_at(self, t: np.ndarray | float) -> np.ndarray:
        """Planned position at plan-relative time(s) t (held at the goal after the end)."""
        return self._eval(t, 0)

    def velocity_at(self, t: np.ndarray | float) -> np.ndarray:
        return self._eval(t, 1)

    def acceleration_at(self, t: np.ndarray | float) -> np.ndarray:
        return self._eval(t, 2)


# ---------------------------------------------------------------------------- cost terms
def phi(c: np.ndarray, s_f: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's C^2 clearance penalty phi(c) and dphi/dc (elementwise)."""
    c = np.asarray(c, dtype=np.float64)
    val = np.zeros_like(c)
    der = np.zeros_like(c)
    m1 = (c > 0) & (c <= s_f)
    m2 = c > s_f
    val[m1] = c[m1] ** 3
    der[m1] = 3 * c[m1] ** 2
    val[m2] = 3 * s_f * c[m2] ** 2 - 3 * s_f**2 * c[m2] + s_f**3
    der[m2] = 6 * s_f * c[m2] - 3 * s_f**2
    return val, der


def smoothness_cost(Q: np.ndarray) -> tuple[float, np.ndarray]:
    """J_s = sum ||Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i||^2 and its gradient (N, 3)."""
    J = Q[3:] - 3 * Q[2:-1] + 3 * Q[1:-2] - Q[:-3]
    G = np.zeros_like(Q)
    G[3:] += 2 * J
    G[2:-1] -= 6 * J
    G[1:-2] += 6 * J
    G[:-3] -= 2 * J
    return float(np.sum(J * J)), G


def feasibility_cost(Q: np.ndarray, dt: float, v_lim: float, a_lim: float) -> tuple[float, np.ndarray]:
    """J_f: per-axis quadratic hinge on velocity and acceleration control points (EGO's default)."""
    G = np.zeros_like(Q)
    V = (Q[1:] - Q[:-1]) / dt
    ev = np.maximum(np.abs(V) - v_lim, 0.0)
    dV = 2 * ev * np.sign(V) / dt
    G[1:] += dV
    G[:-1] -= dV
    A = (Q[2:] - 2 * Q[1:-1] + Q[:-2]) / dt**2
    ea = np.maximum(np.abs(A) - a_lim, 0.0)
    dA = 2 * ea * np.sign(A) / dt**2
    G[2:] += dA
    G[1:-1] -= 2 * dA
    G[:-2] += dA
    return float(np.sum(ev * ev) + np.sum(ea * ea)), G


def collision_cost(Q: np.ndarray, pairs: Pairs, s_f: float) -> tuple[float, np.ndarray]:
    """J_c = sum_ij phi(s_f - (Q_i - p_ij) . v_ij) and its gradient (N, 3)."""
    G = np.zeros_like(Q)
    if len(pairs) == 0:
        return 0.0, G
    d = np.einsum("pk,pk->p", Q[pairs.idx] - pairs.p, pairs.v)
    val, der = phi(s_f - d, s_f)
    np.add.at(G, pairs.idx, -der[:, None] * pairs.v)
    return float(val.sum()), G


def bounds_cost(Q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, np.ndarray]:
    """Quadratic hinge keeping control points (hence the curve) inside the workspace box."""
    el = np.maximum(lo - Q, 0.0)
    eh = np.maximum(Q - hi, 0.0)
    return float(np.sum(el * el) + np.sum(eh * eh)), 2 * (eh - el)


# ---------------------------------------------------------------------------- helpers
def _min_jerk(p0, v0, a0, p1, T, t):
    """Quintic from (p0, v0, a0) to (p1, 0, 0) over T, evaluated at times t (M,) -> (M, 3)."""
    s = np.asarray(t, float)[:, None] / T
    # x(s) = p0 + v0 T s + a0 T^2 s^2 / 2 + c3 s^3 + c4 s^4 + c5 s^5 with end p1 at rest (s = 1).
    A = np.array([[1, 1, 1], [3, 4, 5], [6, 12, 20]], float)
    rhs = np.stack([p1 - p0 - v0 * T - 0.5 * a0 * T * T, -(v0 * T + a0 * T * T), -(a0 * T * T)])
    c = np.linalg.solve(A, rhs)  # rows c3, c4, c5 (per axis)
    return p0 + v0 * T * s + 0.5 * a0 * T * T * s**2 + c[0] * s**3 + c[1] * s**4 + c[2] * s**5


def _initial_duration(p0, v0, a0, g, lim: Limits, prm: EgoParams) -> float:
    D = np.abs(g - p0)
    vl = prm.time_margin * lim.v_max
    al = prm.time_margin * lim.a_max
    T = max(0.3, float(np.max(1.875 * D / vl)), float(np.sqrt(np.max(5.7735 * D / al))))
    for _ in range(12):  # a moving start can need longer
        ts = np.linspace(0.0, T, 41)
        x = _min_jerk(p0, v0, a0, g, T, ts)
        v = np.gradient(x, ts, axis=0)
        a = np.gradient(v, ts, axis=0)
        if np.max(np.abs(v)) <= lim.v_max and np.max(np.abs(a[1:-1])) <= lim.a_max * 1.05:
            break
        T *= 1.25
    return T


def _brake_then_go(p0, v0, a0, g, lim: Limits, prm: EgoParams):
    """Initial trajectory of the braking fallback: a quintic from (p0, v0, a0) to rest at p_b,
    about where a braking at half the limit stops, then the rest-to-rest quintic p_b -> g.
    Returns (sampler t -> (M, 3), duration); C^2 at the junction (both at rest)."""
    al = 0.5 * prm.time_margin * lim.a_max
    Tb = float(np.clip(3.0 * np.max(np.abs(v0)) / al, 0.2, 1.0))
    for _ in range(8):  # the braking quintic within the limits' time margin
        pb = p0 + 0.5 * v0 * Tb + a0 * Tb * Tb / 12.0
        ts = np.linspace(0.0, Tb, 21)
        x = _min_jerk(p0, v0, a0, pb, Tb, ts)
        v = np.gradient(x, ts, axis=0)
        acc = np.gradient(v, ts, axis=0)
        if np.max(np.abs(acc[1:-1])) <= prm.time_margin * lim.a_max:
            break
        Tb *= 1.25
    T2 = _initial_duration(pb, np.zeros(3), np.zeros(3), g, lim, prm)
    z = np.zeros(3)

    def sample(t):
        t = np.asarray(t, float)
        out = np.empty((t.shape[0], 3))
        m = t < Tb
        if m.any():
            out[m] = _min_jerk(p0, v0, a0, pb, Tb, t[m])
        if (~m).any():
            out[~m] = _min_jerk(pb, z, z, g, T2, np.minimum(t[~m] - Tb, T2))
        return out

    return sample, Tb + T2


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive [a, b] runs of True in a 1-D boolean array."""
    out = []
    i, n = 0, mask.shape[0]
    while i < n:
        if mask[i]:
            j = i
            while j + 1 < n and mask[j + 1]:
                j += 1
            out.append((i, j))
            i = j + 1
        else:
            i += 1
    return out


def _surface_along(scene: Scene, X: np.ndarray, Qj: np.ndarray, step: float) -> np.ndarray:
    """For each ray X_j -> Q_j (J, 3), the first point where it enters an obstacle (sdf < 0),
    refined by bisection; NaN rows where it never does."""
    J = X.shape[0]
    dvec = Qj - X
    L = np.linalg.norm(dvec, axis=1)
    need = J * max(2.0, float(np.ceil(L.max() / step)) + 1.0)
    if not need <= scene.params.max_check_samples:
        raise WorkCapExceeded("check_samples", need, scene.params.max_check_samples)
    n = max(2, int(np.ceil(L.max() / step)) + 1)
    s = np.linspace(0.0, 1.0, n)
    pts = X[:, None, :] + s[None, :, None] * dvec[:, None, :]
    sd = scene.signed_distance(pts.reshape(-1, 3)).reshape(J, n)
    inside = sd < 0
    hit = inside.any(axis=1)
    first = np.argmax(inside, axis=1)
    out = np.full((J, 3), np.nan)
    rows = np.nonzero(hit & (first > 0))[0]
    if rows.size:
        lo = s[first[rows] - 1]
        hi = s[first[rows]]
        for _ in range(6):
            mid = 0.5 * (lo + hi)
            pm = X[rows] + mid[:, None] * dvec[rows]
            ins = scene.signed_distance(pm) < 0
            hi = np.where(ins, mid, hi)
            lo = np.where(ins, lo, mid)
        out[rows] = X[rows] + lo[:, None] * dvec[rows]
    rows0 = np.nonzero(hit & (first == 0))[0]
    out[rows0] = X[rows0]
    return out


def _gradient_pairs(scene: Scene, Q: np.ndarray, js: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fallback pairs from the local distance field: v = grad sdf, p = Q - sdf * v."""
    if js.size == 0:
        return js, np.zeros((0, 3)), np.zeros((0, 3))
    d, g = scene.distance_gradient(Q[js])
    ok = np.linalg.norm(g, axis=1) > 0.5
    js, d, g = js[ok], d[ok], g[ok]
    return js, Q[js] - d[:, None] * g, g


def _make_pairs(
    Q: np.ndarray,
    scene: Scene,
    bad_seg: np.ndarray,
    free_lo: int,
    free_hi: int,
    thr: float,
    prm: EgoParams,
    stats: dict,
    deadline: "_Deadline | None" = None,
    early: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs for control points inside runs of bad control-polygon segments (notes A4); the
    first ``early`` free control points get distance-gradient pairs (a moving start)."""
    N = Q.shape[0]
    grid = scene.grid
    res = grid.resolution
    ctrl_sdf = scene.signed_distance(Q)
    all_idx, all_p, all_v = [], [], []
    for a, b in _runs(bad_seg):
        # Segment i joins Q_i and Q_{i+1}; widen to free control points on both sides.
        lo_i, hi_i = a, b + 1
        if hi_i - lo_i < 2:
            lo_i, hi_i = lo_i - 1, hi_i + 1
        elif early and a <= free_lo + early:
            # near the start Q_a gets a pair too: there the fixed start state leaves the first
            # free points as the only levers on the curve
            lo_i -= 1
        while lo_i > 0 and ctrl_sdf[lo_i] < thr:
            lo_i -= 1
        while hi_i < N - 1 and ctrl_sdf[hi_i] < thr:
            hi_i += 1
        lo_i, hi_i = max(lo_i, 0), min(hi_i, N - 1)
        js = np.arange(max(lo_i + 1, free_lo), min(hi_i - 1, free_hi) + 1)
        if js.size == 0:
            continue
        res_a = astar_world(
            grid,
            Q[lo_i],
            Q[hi_i],
            prm.astar,
            snap_radius=prm.snap_radius,
            budget=None if deadline is None else deadline.passed,
        )
        if deadline is not None:
            deadline.check()
        stats["astar_expansions"] = stats.get("astar_expansions", 0) + res_a.expansions
        stats["astar_calls"] = stats.get("astar_calls", 0) + 1
        if not res_a.ok or res_a.path.shape[0] < 2:
            stats["astar_fail"] = stats.get("astar_fail", 0) + 1
            if res_a.reason in ("no_path", "budget"):
                # No guide path around this obstacle: the caller gives up instead of spending
                # further rounds on an (almost surely) infeasible problem.
                stats["astar_fatal"] = res_a.reason
            gj, gp, gv = _gradient_pairs(scene, Q, js)
            all_idx.append(gj), all_p.append(gp), all_v.append(gv)
            continue
        G = np.vstack([Q[lo_i], res_a.path, Q[hi_i]])
        R = Q[js + 1] - Q[js - 1]
        S = np.einsum("jkd,jd->jk", G[None, :, :] - Q[js][:, None, :], R)
        cross = (S[:, :-1] <= 0) & (S[:, 1:] > 0)
        has = cross.any(axis=1)
        K = G.shape[0]
        mid = (K - 1) / 2.0
        # Several crossings: take the one nearest to the middle of the guide path (EGO starts there).
        kk = np.where(cross, np.abs(np.arange(K - 1) - mid)[None, :], np.inf).argmin(axis=1)
        rows = np.nonzero(has)[0]
        X = np.zeros((js.size, 3))
        if rows.size:
            k = kk[rows]
            s0, s1 = S[rows, k], S[rows, k + 1]
            w = (-s0 / np.maximum(s1 - s0, 1e-15))[:, None]
            X[rows] = G[k] + w * (G[k + 1] - G[k])
        dirv = X - Q[js]
        nrm = np.linalg.norm(dirv, axis=1)
        good = has & (nrm > 1e-6)
        got = np.zeros(js.size, dtype=bool)
        if good.any():
            r = np.nonzero(good)[0]
            v = dirv[r] / nrm[r, None]
            p = _surface_along(scene, X[r], Q[js[r]], 0.5 * res)
            miss = np.isnan(p[:, 0])
            if miss.any():
                # Q_j is outside the obstacle (only within the clearance): the surface point is
                # the nearest one, giving d = sdf(Q_j) along v at most.
                d, g = scene.distance_gradient(Q[js[r[miss]]])
                p[miss] = Q[js[r[miss]]] - d[:, None] * g
            all_idx.append(js[r]), all_p.append(p), all_v.append(v)
            got[r] = True
        if (~got).any():
            if got.any():
                # Fill-in: control points without an intersection copy the nearest pair (EGO l.285-301).
                src = np.nonzero(got)[0]
                tgt = np.nonzero(~got)[0]
                nn = np.abs(src[None, :] - tgt[:, None]).argmin(axis=1)
                all_idx.append(js[tgt]), all_p.append(p[nn]), all_v.append(v[nn])
            else:
                gj, gp, gv = _gradient_pairs(scene, Q, js)
                all_idx.append(gj), all_p.append(gp), all_v.append(gv)
    if not all_idx:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    idx, pp, vv = np.concatenate(all_idx), np.concatenate(all_p), np.concatenate(all_v)
    first = idx < free_lo + early
    if first.any():
        # the first free control points follow the start's momentum: a guide-path direction
        # (sideways around the obstacle) can ask for more acceleration than the limits give,
        # while moving straight away from the surface (braking included) is always open
        gj, gp, gv = _gradient_pairs(scene, Q, np.unique(idx[first]))
        idx, pp, vv = (
            np.concatenate([idx[~first], gj]),
            np.concatenate([pp[~first], gp]),
            np.concatenate([vv[~first], gv]),
        )
    return idx, pp, vv


#: control points after the fixed start ones that get distance-gradient pairs from a start
#: moving faster than _EARLY_MIN_SPEED (m/s, per axis); from rest the guide-path pairs do better
_EARLY = 3
_EARLY_MIN_SPEED = 0.02


class _Deadline:
    """The plan's budgets: CPU time on this thread's clock (``EgoParams.max_plan_cpu_s``) and
    wall time (``max_plan_wall_s``); either may be None."""

    def __init__(self, cpu_s: float | None, wall_s: float | None = None) -> None:
        self._budgets = [
            (cap, clock, s, clock() + s)
            for cap, clock, s in (("plan_cpu", time.thread_time, cpu_s), ("plan_wall", time.monotonic, wall_s))
            if s is not None
        ]

    def _over(self):
        for cap, clock, s, end in self._budgets:
            now = clock()
            if now > end:
                return cap, now - end + s, s
        return None

    def passed(self) -> bool:
        return self._over() is not None

    def check(self) -> None:
        over = self._over()
        if over is not None:
            raise WorkCapExceeded(*over)


_MAX_CHECK_SAMPLES = 20000
#: a plan longer than this is a failure, not something to sample (re-timing diverged)
MAX_PLAN_DURATION_S = 60.0


def _check_samples(sp: UniformBSpline, step: float, v_hint: float) -> np.ndarray:
    n = int(np.ceil(min(sp.duration, MAX_PLAN_DURATION_S) * v_hint / step)) + 1
    n = min(max(n, 8 * (sp.ctrl.shape[0] - 3) + 1), _MAX_CHECK_SAMPLES)
    return np.linspace(0.0, sp.duration, n)


def check_trajectory(
    sp: UniformBSpline,
    scene: Scene,
    lim: Limits,
    step: float = 0.004,
    start_clearance: float | None = None,
) -> dict:
    """Fine check of a spline: clearance, limit ratios and the times that violate the clearance.

    While the start itself is closer than r_ee + s_m (the end-effector may begin near an obstacle),
    the curve only has to move away until it first reaches the clearance.
    """
    thr = scene.params.clearance
    t = _check_samples(sp, step, lim.v_max)
    x = sp.evaluate(t)
    d = scene.signed_distance(x) if len(scene) else np.full(t.shape, np.inf)
    req = np.full(t.shape, thr)
    if start_clearance is not None and start_clearance < thr:
        reached = np.nonzero(d >= thr)[0]
        k = reached[0] if reached.size else t.shape[0]
        req[:k] = start_clearance - 2e-3
    bad = d < req
    v = sp.evaluate(t, 1)
    # Acceleration is piecewise linear: the extremes are at the knots.
    knots = sp.dt * np.arange(sp.ctrl.shape[0] - 2)
    a_lo = sp.evaluate(np.maximum(knots - 1e-9, 0.0), 2)
    a_hi = sp.evaluate(knots, 2)
    vr = float(np.max(np.abs(v)) / lim.v_max)
    ar = float(max(np.max(np.abs(a_lo)), np.max(np.abs(a_hi))) / lim.a_max)
    in_ws = scene.in_workspace(x, tol=1e-6)
    return {
        "t": t,
        "bad": bad,
        "min_clearance": float(np.min(d)) if d.size else float("inf"),
        "vel_ratio": vr,
        "acc_ratio": ar,
        "in_workspace": bool(np.all(in_ws)),
        "collision_free": not bool(bad.any()),
    }


class _FusedCost:
    """lambda_s J_s + lambda_c J_c + lambda_f J_f + lambda_b J_b as a function of preconditioned
    free variables y (flat, nf*3), with X_free = M y.

    The unscaled third-difference chain of J_s is very ill-conditioned in the control points, so
    the solver works in y = L^T X where L L^T is the Hessian of J_s in the free points (J_s is then
    |y|^2 plus a linear term). Every term is linear-in-y before its nonlinearity, so the stencils,
    the preconditioner and the pair projections are folded into a few precomputed matrices: one
    evaluation is a handful of small products. Tests check it against the separate cost functions.
    """

    def __init__(self, Q, free_lo, free_hi, dt, pairs: Pairs, s_f, lam, v_lim, a_lim, lo, hi):
        N = Q.shape[0]
        fr = slice(free_lo, free_hi + 1)
        nf = free_hi - free_lo + 1
        eye = np.eye(N)
        D3 = eye[3:] - 3 * eye[2:-1] + 3 * eye[1:-2] - eye[:-3]
        D1 = (eye[1:] - eye[:-1]) / dt
        D2 = (eye[2:] - 2 * eye[1:-1] + eye[:-2]) / dt**2
        D = np.vstack([D3, D1, D2])
        H = D3[:, fr].T @ D3[:, fr] + 1e-9 * np.eye(nf)
        Lt = np.linalg.cholesky(H).T
        self.Lt = Lt
        self.M = np.linalg.inv(Lt)  # X_free = M y
        self.Mt = self.M.T.copy()
        Qfix = Q.copy()
        Qfix[fr] = 0.0
        self.Q = Q.copy()
        self.fr = fr
        self.nf = nf
        self.R0 = D @ Qfix
        self.K = D[:, fr] @ self.M
        self.Kt = self.K.T.copy()
        self.n3 = D3.shape[0]
        self.lim = np.concatenate([np.full(D1.shape[0], v_lim), np.full(D2.shape[0], a_lim)])[:, None]
        self.lim_all = np.concatenate([np.zeros((self.n3, 1)), self.lim])
        self.w = np.concatenate([np.full((self.n3, 1), lam[0]), np.full((self.lim.shape[0], 1), lam[2])])
        self.lam = lam
        self.s_f = s_f
        self.lo, self.hi = lo, hi
        self.mid = 0.5 * (np.asarray(lo, float) + np.asarray(hi, float))
        self.half = 0.5 * (np.asarray(hi, float) - np.asarray(lo, float))
        self.np = len(pairs)
        if self.np:
            # d_p = v_p . X[i_p] - p_p . v_p = C[p] . y - pdot[p]
            rows = self.M[pairs.idx - free_lo]  # (P, nf)
            self.C = (rows[:, :, None] * pairs.v[:, None, :]).reshape(self.np, nf * 3)
            self.Ct = self.C.T.copy()
            self.pdot = np.einsum("pk,pk->p", pairs.p, pairs.v)
            self.cp0 = s_f + self.pdot  # c = s_f - d = cp0 - C y
        self.n_evals = 0

    def to_y(self, X: np.ndarray) -> np.ndarray:
        return (self.Lt @ X.reshape(-1, 3)).ravel()

    def to_x(self, y: np.ndarray) -> np.ndarray:
        return (self.M @ y.reshape(-1, 3)).ravel()

    def __call__(self, y: np.ndarray) -> tuple[float, np.ndarray]:
        # J_s rows are the hinge rows with limit 0 (|J| - 0 = |J|, sign(J) |J| = J): one pass
        self.n_evals += 1
        Y = y.reshape(self.nf, 3)
        R = self.R0 + self.K @ Y
        E = np.abs(R)
        E -= self.lim_all
        np.maximum(E, 0.0, out=E)
        WE = self.w * E
        f = float((WE * E).sum())
        G = self.Kt @ np.copysign(2.0 * WE, R)
        X = self.M @ Y
        ex = np.abs(X - self.mid)
        ex -= self.half
        if ex.max() > 0.0:
            np.maximum(ex, 0.0, out=ex)
            f += self.lam[3] * float((ex * ex).sum())
            G += self.Mt @ np.copysign((2 * self.lam[3]) * ex, X - self.mid)
        g = G.ravel()
        if self.np:
            c = self.cp0 - self.C @ y
            if c.max() > 0.0:
                sf = self.s_f
                cp = np.maximum(c, 0.0)
                quad = c > sf
                val = np.where(quad, 3 * sf * c * c - 3 * sf * sf * c + sf**3, cp**3)
                der = np.where(quad, 6 * sf * c - 3 * sf * sf, 3 * cp * cp)
                f += self.lam[1] * float(val.sum())
                g = g + self.Ct @ (-self.lam[1] * der)
        return f, g


# ---------------------------------------------------------------------------- planner
def _validate_vec(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


def push_out(
    scene: Scene, p: np.ndarray, clearance: float, max_push: float, iters: int = 8, step: float = 0.005
) -> np.ndarray | None:
    """A point near ``p`` with at least ``clearance`` to every obstacle, inside the workspace and
    at most ``max_push`` from ``p``; None if there is none (an enclosed goal).

    First steps along the distance gradient (one obstacle: a single step); where that does not
    settle within ``iters`` steps (between obstacles the steps zig-zag from one to the other) or
    ends farther than ``max_push``, the nearest point of a lattice (spacing ``step``, at most 21
    points a side) in the ball of radius ``max_push`` with the clearance, drawn back toward ``p``
    by bisection along the segment while it keeps the clearance. Deterministic; the lattice
    answer is within half a diagonal of the lattice of the nearest free point."""
    p = np.asarray(p, dtype=np.float64)
    need = clearance - 1e-6

    def free(x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(x)
        return (scene.signed_distance(x) >= need) & scene.in_workspace(x, tol=1e-9)

    q = p.copy()
    for _ in range(iters):
        d, grad = scene.distance_gradient(q[None])
        if d[0] >= clearance - 1e-9:
            break
        q = np.clip(q + (clearance - d[0] + 1e-4) * grad[0], scene.lo, scene.hi)
    if bool(free(q)[0]) and float(np.linalg.norm(q - p)) <= max_push:
        return q
    if not (np.isfinite(max_push) and max_push > 0):
        return None
    h = max(float(step), max_push / 10.0)
    r = int(np.floor(max_push / h))
    ax = h * np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    dist = np.linalg.norm(off, axis=1)
    keep = dist <= max_push
    off, dist = off[keep], dist[keep]
    ok = free(p + off)
    if not ok.any():
        return None
    best = off[ok][np.argsort(dist[ok], kind="stable")[0]]
    lo_s, hi_s = 0.0, 1.0  # p + hi_s * best is free
    for _ in range(8):
        mid = 0.5 * (lo_s + hi_s)
        if bool(free(p + mid * best)[0]):
            hi_s = mid
        else:
            lo_s = mid
    return p + hi_s * best


#: a goal inside the clearance is moved to one with the clearance plus this much (m)
GOAL_PUSH_MARGIN = 1e-3

#: failures of a moving start that the braking fallback retries
_RETRY_REASONS = ("collision", "limits", "workspace")


def plan(
    start_p: np.ndarray,
    goal: np.ndarray,
    scene: Scene,
    start_v: np.ndarray | None = None,
    start_a: np.ndarray | None = None,
    limits: Limits | None = None,
    params: EgoParams | None = None,
) -> PlanResult:
    """Plan a collision-free, limit-respecting motion from the start state to ``goal`` (at rest).

    Deterministic for identical inputs. Never raises for an infeasible problem: see ``reason``.
    """
    lim = limits or Limits()
    prm = params or EgoParams()
    p0 = _validate_vec(start_p, "start_p")
    v0 = np.zeros(3) if start_v is None else _validate_vec(start_v, "start_v")
    a0 = np.zeros(3) if start_a is None else _validate_vec(start_a, "start_a")
    # The executor never moves beyond the limits, so neither does a plan's start; an
    # out-of-limit start (a jump in the committed plan seen through finite differences) would
    # otherwise make re-timing stretch the spline without bound.
    v0 = np.clip(v0, -lim.v_max, lim.v_max)
    a0 = np.clip(a0, -lim.a_max, lim.a_max)
    g_in = _validate_vec(goal, "goal")
    if scene.grid is None:
        raise ValueError("scene must be built with build_grid=True for planning")
    stats: dict = {}
    try:
        deadline = _Deadline(prm.max_plan_cpu_s, prm.max_plan_wall_s)
        res = _plan(p0, v0, a0, g_in, scene, lim, prm, stats, deadline)
        if res.success or res.reason not in _RETRY_REASONS or not np.any(v0 != 0):
            return res
        stats2: dict = {"first_try": res.reason}
        res2 = _plan(p0, v0, a0, g_in, scene, lim, prm, stats2, deadline, brake_first=True)
        return res2 if res2.success else res
    except WorkCapExceeded as exc:
        stats["work_cap"] = exc.cap
        stats["work_cap_need"] = exc.need
        g = np.clip(g_in, scene.lo, scene.hi)
        return PlanResult(
            False,
            "work_cap",
            np.zeros((0, 3)),
            np.zeros(0),
            None,
            p0,
            g,
            goal_clipped=bool(np.any(np.abs(g - g_in) > 1e-12)),
            info=stats,
        )


def _plan(
    p0,
    v0,
    a0,
    g_in,
    scene: Scene,
    lim: Limits,
    prm: EgoParams,
    stats: dict,
    deadline: _Deadline,
    brake_first: bool = False,
) -> PlanResult:
    """:func:`plan` after input validation; raises :class:`WorkCapExceeded` past a cap."""
    g = np.clip(g_in, scene.lo, scene.hi)
    clipped = bool(np.any(np.abs(g - g_in) > 1e-12))
    thr = scene.params.clearance
    s_f = thr + prm.clearance_extra

    def fail(reason: str, sp: UniformBSpline | None = None, **kw) -> PlanResult:
        return PlanResult(
            False, reason, np.zeros((0, 3)), np.zeros(0), sp, p0, g, goal_clipped=clipped, info=stats, **kw
        )

    d_goal = float(scene.signed_distance(g)) if len(scene) else np.inf
    if d_goal < thr:
        g_free = push_out(scene, g, thr + GOAL_PUSH_MARGIN, prm.goal_push_max)
        if g_free is None:
            return fail("goal_blocked", min_clearance=d_goal)
        stats["goal_pushed_m"] = float(np.linalg.norm(g_free - g))
        g = g_free
    d_start = float(scene.signed_distance(p0)) if len(scene) else np.inf
    # a start closer than r_ee (the hand touching an obstacle, where the policy alone got stuck)
    # is planned from: the curve only has to move away until it reaches the clearance; only a
    # start inside an obstacle fails
    if d_start <= 0.0:
        return fail("start_in_collision", min_clearance=d_start)

    if not scene.in_workspace(p0, tol=1e-6)[0]:
        # the final check requires the whole curve in the workspace, its start included: a
        # start outside can only fail, and planning from far away would only cost time
        return fail("workspace")

    if brake_first:
        init, T = _brake_then_go(p0, v0, a0, g, lim, prm)
    else:
        T = _initial_duration(p0, v0, a0, g, lim, prm)

        def init(t):
            return _min_jerk(p0, v0, a0, g, T, t)

    M = int(np.clip(np.ceil(T / prm.ctrl_dt), prm.min_segments, prm.max_segments))
    dt = T / M
    ts = dt * np.arange(M + 1)
    sp = fit_bspline(init(ts), dt, v0, a0, None, None, hard_boundary=True)
    Q = sp.ctrl.copy()
    N = Q.shape[0]
    free_lo, free_hi = 3, N - 4  # decision variables Q_3..Q_{N-4}
    early = _EARLY if float(np.max(np.abs(v0))) > _EARLY_MIN_SPEED else 0
    pairs = Pairs()
    lam_c = prm.lambda_c
    v_lim = prm.limit_margin * lim.v_max
    a_lim = prm.limit_margin * lim.a_max
    n_evals = 0
    retimes = 0
    rounds = 0
    chk = None

    # Initial pairs from the (possibly colliding) initial curve.
    if len(scene):
        bad_seg = scene.polyline_clearance(Q, 0.5 * scene.grid.resolution) < thr
        idx, pp, vv = _make_pairs(Q, scene, bad_seg, free_lo, free_hi, thr, prm, stats, deadline, early)
        pairs.extend(idx, pp, vv)
        if "astar_fatal" in stats:
            return fail("no_path" if stats["astar_fatal"] == "no_path" else "astar_budget", sp)

    for rounds in range(1, prm.max_rounds + 1):
        deadline.check()
        if free_hi >= free_lo:
            cost = _FusedCost(
                Q,
                free_lo,
                free_hi,
                dt,
                pairs,
                s_f,
                (prm.lambda_s, lam_c, prm.lambda_f, prm.lambda_b),
                v_lim,
                a_lim,
                scene.lo,
                scene.hi,
            )
            r = minimize(
                cost,
                cost.to_y(Q[free_lo : free_hi + 1]),
                jac=True,
                method="L-BFGS-B",
                options={
                    "maxiter": prm.lbfgs_maxiter,
                    "maxcor": prm.lbfgs_maxcor,
                    "ftol": prm.lbfgs_ftol,
                    "gtol": prm.lbfgs_gtol,
                },
            )
            n_evals += cost.n_evals
            stats.setdefault("lbfgs", []).append((int(r.nit), int(r.status), str(r.message)[:30]))
            Q[free_lo : free_hi + 1] = cost.to_x(r.x).reshape(-1, 3)
        sp = UniformBSpline(Q.copy(), dt)
        chk = check_trajectory(sp, scene, lim, prm.check_step, d_start)
        if not chk["collision_free"]:
            # Rebound: pairs for the new colliding parts (notes A5).
            bad_t = chk["t"][chk["bad"]]
            seg_of_t = np.minimum((bad_t / dt).astype(np.int64), N - 4) + 1  # middle polygon segment
            bad_seg = scene.polyline_clearance(Q, 0.5 * scene.grid.resolution) < thr
            bad_seg[np.unique(seg_of_t)] = True
            idx, pp, vv = _make_pairs(Q, scene, bad_seg, free_lo, free_hi, thr, prm, stats, deadline, early)
            if "astar_fatal" in stats:
                break
            if idx.size:
                # Keep only pairs of control points whose existing pairs are all satisfied: those
                # meet a new obstacle; unsatisfied ones need a stronger weight instead.
                if len(pairs):
                    dd = np.einsum("pk,pk->p", Q[pairs.idx] - pairs.p, pairs.v)
                    unsat = np.zeros(N, dtype=bool)
                    np.logical_or.at(unsat, pairs.idx, dd < s_f - 0.25 * scene.grid.resolution)
                    keep = ~unsat[idx]
                else:
                    keep = np.ones(idx.size, dtype=bool)
                if keep.any():
                    pairs.extend(idx[keep], pp[keep], vv[keep])
                if not keep.all():
                    lam_c *= 2.0
            else:
                lam_c *= 2.0
            continue
        ratio_v = chk["vel_ratio"]
        ratio_a = chk["acc_ratio"]
        if ratio_v <= 1 + prm.limit_tol and ratio_a <= 1 + prm.limit_tol:
            break
        if retimes >= prm.max_retime:
            break
        # Time re-allocation (notes A6): stretch the knot span, keep geometry, re-impose the start state.
        ratio = max(ratio_v, np.sqrt(ratio_a)) * 1.02
        if not np.isfinite(ratio) or dt * ratio * (N - 3) > MAX_PLAN_DURATION_S:
            break  # unreachable limits (e.g. a start state beyond them): fail on the check below
        retimes += 1
        knots_pts = sp.evaluate(dt * np.arange(N - 2))
        dt = dt * min(ratio, 4.0)
        sp = fit_bspline(knots_pts, dt, v0, a0, None, None, hard_boundary=True)
        Q = sp.ctrl.copy()
    stats["retimes"] = retimes
    stats["lambda_c"] = lam_c
    if chk is None:  # unreachable: max_rounds >= 1
        return fail("bad_input", sp)
    common = dict(
        min_clearance=chk["min_clearance"],
        max_vel_ratio=chk["vel_ratio"],
        max_acc_ratio=chk["acc_ratio"],
        rounds=rounds,
        n_pairs=len(pairs),
        n_evals=n_evals,
    )
    if not chk["collision_free"]:
        fatal = stats.get("astar_fatal")
        reason = "collision" if fatal is None else ("no_path" if fatal == "no_path" else "astar_budget")
        return fail(reason, sp, **common)
    if chk["vel_ratio"] > 1 + prm.limit_tol or chk["acc_ratio"] > 1 + prm.limit_tol:
        return fail("limits", sp, **common)
    if not chk["in_workspace"]:
        return fail("workspace", sp, **common)
    n_out = int(np.ceil(sp.duration / prm.out_dt - 1e-9))
    times = prm.out_dt * np.arange(n_out + 1)
    return PlanResult(True, "ok", sp.evaluate(times), times, sp, p0, g, goal_clipped=clipped, info=stats, **common)
