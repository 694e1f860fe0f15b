"""Spatial-temporal refinement of an action chunk (the paper's eq. 12) with MINCO.

Problem. Given the keypoints a_0..a_{K-1} of the chunk actions that will be executed (one per
step, keypoint 0 at the splice step) and the committed trajectory's state (p, v, a) at the splice
step, find the quintic spline A(t) and piece durations T_1..T_{K-1} minimizing

    J = λ_E ∫‖A‴‖²_W dt + λ_T ΣT + λ_P J_P

with A passing through keypoints 1..K-1 at the piece ends (hard waypoints). Costs are in SI units
(seconds, metres), so the λs mean what GCOPTER's weights mean; the computation itself runs in
step time (1.0 = Δt) and the returned :class:`~common.trajectory.Trajectory` is in step time.

Choices, and why:

- **Start.** The trajectory starts exactly at the given start state, so consecutive chunks join
  C² (position, velocity and acceleration match at the splice). Keypoint 0 sits at the same step
  and is therefore replaced by the start position; ``RefineResult.start_gap`` reports how far the
  chunk's first action was from the committed state (one term of what CON measures).
- **Tail.** ``tail="free"`` (default): end velocity and acceleration are free, which gives the
  natural minimum-jerk end conditions jerk = snap = 0. The next chunk splices in before the end
  of this one, so forcing a stop there would only slow the motion down. ``tail="stop"`` forces
  zero end velocity and acceleration.
- **Durations.** T_i = T_min + h(φ(τ_i)) with GCOPTER's C² map φ: ℝ → ℝ>0 (notes B5) and the
  saturation h(u) = uU/(u + U), U = T_max − T_min, so T_i ∈ (T_min, T_max) for every τ; the
  optimizer works on τ. h(u) ≈ u while u ≪ U, so in the usual range this is GCOPTER's map.
  T_min (default 0.5 steps) keeps durations away from 0: without it a pause (repeated
  keypoints, zero energy) would be squeezed towards zero time by λ_T. T_max
  (:func:`duration_bounds`: a few times what the longest piece needs at the v/a limits, at least
  ``max_duration``) keeps every trial point of the line search well conditioned: unbounded, a
  long step once drove durations to 1e8 steps, where M(T) is numerically singular.
  ``time_mode="fixed_total"`` instead keeps ΣT equal to the initial total (K−1 steps by default)
  and only redistributes it, T = T_min + (ΣT − N·T_min)·softmax(τ); then λ_T plays no part and
  the refined chunk ends on the step the executor expects.
- **Weights.** λ_T = 5000 balances, at the nominal one step per keypoint, the jerk that ~2 mm of
  keypoint noise produces (the benchmark's chunks keep ~6.6 of 7 steps on average). With much
  smoother keypoints the same λ_T speeds the motion up until T_min or the v/a limits bind; with
  noisier ones it slows it down. Rot6d energy is weighted by ``rot_length``² (0.01): the jerk of a
  point 10 cm from the flange. λ_P = 1e6 on the cubed normalized violation keeps the remaining
  violation well inside the 3 % (v, a) and 2 mm (box) margins.
- **Repeated keypoints** are legal (a robot that pauses) and give a valid trajectory: the linear
  system M(T) is non-singular for any T > 0 whatever the waypoints are, and T_min prevents the
  time collapse. Zero, negative or over-the-cap (``max_duration_cap``) initial durations and
  NaN/Inf input raise ``ValueError``.
- **Never raises on valid input.** A trial point where M(T) is singular in floating point or
  the cost or gradient is not finite counts as +inf for the line search (a rejected step). If no
  finite solution is left, :func:`refine` returns ``success=False`` with a reason and a
  fallback trajectory: rest-to-rest quintics through the keypoints from the start state (finite,
  C² at the splice); the service then passes the keypoints through, flagged.
- **Penalties** J_P: workspace box on position, gripper range, per-axis velocity and acceleration
  limits on position; each violation is normalized (by ``pos_scale``, v_max, a_max), cubed (C²,
  the paper's k = 3), and integrated over each piece with κ+1 trapezoid-weighted samples (notes
  B6). The limits are shrunk by a small margin so the true limits hold after convergence;
  ``RefineResult.bounds_ok`` is then checked by dense sampling of the final trajectory. If the
  check fails, λ_P is raised tenfold and the solve is warm-restarted (``penalty_retries`` times).
- **Gripper.** With the default D = 10 layout the gripper (dim 9) is a command between 0 and 1,
  often a step. A C⁴ spline through a step overshoots the range whatever the timing, so the
  gripper dim is interpolated rest-to-rest (quintic smoothstep per piece, monotone between
  keypoints, C² with the start state) on the optimized durations, and does not enter J.
  ``gripper_rest_to_rest=False`` puts it into MINCO like the other dims.

Solver. A small L-BFGS (:func:`lbfgs`, LBFGS-Lite's structure: Lewis-Overton line search,
cautious updates) with a diagonal preconditioner from the per-piece energies, stopping on a
relative decrease below ``rel_tol`` (1e-3) over 2 iterations or at ``max_iter``; ~8 iterations and
~11 evaluations per chunk on the benchmark, whose costs end within ~0.3 % of a tight solve. Each
line search's first trial moves no variable by more than ``max_move`` (2 in τ): the diagonal
preconditioner ignores the limit penalty, and on a too-fast chunk its step was 1e4 in τ. For
the same reason L-BFGS scales that diagonal down by the newest pair's curvature where the
penalty is stiffer than the estimate, and an Armijo failure backtracks to the quadratic model's
minimizer rather than halving: on closed-loop chunks that start far behind their keypoints or
move at the limits (one step per piece, soft waypoints), the unit step was ~1000× too long in
each of 60 iterations, ~10 bisections apiece, ~500–650 evaluations and about a second per chunk.
A penalty retry tightens ``rel_tol`` tenfold with each raise of λ_P (see :func:`refine`).
Work caps: more than ``max_pieces`` pieces raise :class:`WorkCapExceeded` before anything is
built; ``max_evaluations`` bounds the cost evaluations of one call, all solves together (a
solve it stops keeps its best point, and ``RefineResult.work_cap`` says so).

Softened waypoints (``waypoint_weight`` set): the waypoints q_1..q_{K-1} become decision
variables with the extra cost w Σ‖q_i − a_i‖² (SI units). The refined trajectory then no longer
passes exactly through the chunk's actions: ISJ goes down (the spline need not follow the
policy's sample noise) while the trajectory deviates from the chunk by roughly (energy gradient)/w.
CON measured against the raw chunk grows by that deviation; at the splice itself continuity is
unchanged (the start state is always exact). As w → ∞ it recovers the hard problem. For scale:
a waypoint's jerk-energy stiffness is ~1e7 per m² at one-step pieces, so w must be of that
order for the waypoints to stay within about a millimetre. Rest-to-rest dims (the gripper) keep
hard waypoints. Soft waypoints can also pull a keypoint that lies outside the box back inside,
which hard waypoints cannot.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from common.config import DEFAULT_LIMITS, DEFAULT_TIMING
from common.trajectory import Trajectory
from services.refiner.minco import MincoS3, SingularSystemError, energy, energy_and_grad

__all__ = [
    "RefineParams",
    "RefineResult",
    "WorkCapExceeded",
    "refine",
    "lbfgs",
    "time_map",
    "time_map_inverse",
    "bounded_time_map",
    "bounded_time_map_inverse",
    "duration_bounds",
    "check_bounds",
]


class WorkCapExceeded(ValueError):
    """A problem larger than a work cap of :class:`RefineParams` (``cap`` names it: "pieces"),
    refused before anything of its size is built. A ValueError like the other input errors."""

    def __init__(self, cap: str, need: float, limit: float) -> None:
        self.cap = cap
        self.need = float(need)
        self.limit = float(limit)
        super().__init__(f"work cap {cap}: needs {self.need:.4g}, cap {self.limit:.4g}")


@dataclass(frozen=True)
class RefineParams:
    """Weights, limits and solver settings. Limits are SI (m, m/s, m/s²).

    The defaults are what the refiner service runs: the stack's timing and limits, one step per
    piece (``time_mode="fixed"``) and soft waypoints. The paper's free-time formulation is
    ``time_mode="free", waypoint_weight=None``.
    """

    lambda_energy: float = 1.0  # λ_E on ∫‖jerk‖² (SI)
    lambda_time: float = 5000.0  # λ_T on total duration (s); see the module docstring
    lambda_penalty: float = 1.0e6  # λ_P on the normalized limit penalty
    dt: float = DEFAULT_TIMING.dt  # seconds per step
    pos_lo: tuple = tuple(DEFAULT_LIMITS.workspace_lo)  # workspace box on dims pos_dims
    pos_hi: tuple = tuple(DEFAULT_LIMITS.workspace_hi)
    pos_dims: tuple = (0, 1, 2)
    vel_max: float = DEFAULT_LIMITS.v_max  # per axis on pos_dims
    acc_max: float = DEFAULT_LIMITS.a_max  # per axis on pos_dims
    gripper_dim: int | None = 9  # used only when dim > gripper_dim
    gripper_range: tuple = (0.0, 1.0)
    gripper_rest_to_rest: bool = True
    energy_weights: tuple | None = None  # (D,) weights of each dim's jerk energy; None: see docs
    rot_length: float = 0.1  # m; default rot6d energy weight is rot_length**2
    pos_scale: float = 0.002  # m; normalizes box violations
    margin: float = 0.03  # fraction of v/a limits held back inside the penalty
    pos_margin: float = 0.002  # m held back inside the box in the penalty
    kappa: int = 8  # penalty samples per piece (κ intervals)
    check_samples: int = 32  # samples per piece for the final bounds check
    init_duration: float = 1.0  # steps, initial guess for every piece
    min_duration: float = 0.5  # steps, T_min of the duration map
    # T_max of the duration map (steps) = clip(slack × the longest piece's need at the v/a
    # limits, max_duration, max_duration_cap); see duration_bounds(). 8 steps is far above the
    # free-mode optimum of noisy chunks (T* grows as the keypoint noise^(1/3): ~1 step at 2 mm),
    # 3× leaves room for the spline's overshoot over a rest-to-rest piece, and the cap stays
    # below the wire's 1e3-step bound on piece durations while keeping M(T) well conditioned.
    max_duration: float = 8.0
    max_duration_slack: float = 3.0
    max_duration_cap: float = 500.0
    max_iter: int = 20  # L-BFGS iterations per solve
    # work caps (docs/ARCHITECTURE.md, "Work caps"). Pieces: a chunk on the wire has at most 64
    # actions (63 pieces), the service refines at most 64 keypoints; each evaluation costs one
    # banded solve of 6 N rows. Evaluations per refine() call, all penalty retries together:
    # recorded stack chunks take at most 81 (BENCHMARKS.md), hostile ones (positions and start
    # states at the wire's bounds) up to ~240; without the cap the bound is (1 +
    # penalty_retries) × max_iter × 16 line-search trials. A solve stopped by it keeps its best
    # point (flagged in RefineResult.work_cap).
    max_pieces: int = 64
    max_evaluations: int = 400
    # ∞-norm cap on each line search's first trial step in the optimizer's variables (τ, and
    # waypoints in m): 2 in τ moves a one-step piece to at most ~3.5 steps or down to ~0.6
    max_move: float = 2.0
    rel_tol: float = 1e-3  # relative cost decrease over 2 iterations to stop
    tail: str = "free"  # "free" or "stop"
    #: "fixed" (T = T_init): one step per piece, so the arm is at action k at step k as in the
    #: demonstrations, and MINCO only shapes the path (C² at the splice, minimum jerk between);
    #: "fixed_total" (ΣT = ΣT_init): keep the chunk's duration, redistribute it between pieces
    #: (retiming cost success: reports/architecture_history.md §2); "free": the paper's λ_T·ΣT term, which may
    #: compress a slow chunk to half its steps and leave the executor without a plan
    time_mode: str = "fixed"
    #: soft waypoints: the trajectory may pass the actions within about a millimetre (weight w on
    #: Σ‖q_i − a_i‖², SI units) instead of through them; None: hard waypoints. Hard waypoints one
    #: step apart, with the start bound C² to the plan being replaced, made the spline ring after
    #: every splice: at δ = 3 the executor clamped acceleration on two thirds of the ticks and
    #: success halved (0.40 against 0.95 with 1e7, 20 episodes; reports/studies/README.md)
    waypoint_weight: float | None = 1e7
    penalty_retries: int = 2

    def __post_init__(self) -> None:
        pos_floats = (
            "lambda_penalty",
            "dt",
            "vel_max",
            "acc_max",
            "pos_scale",
            "init_duration",
            "min_duration",
            "max_duration",
            "max_duration_slack",
            "max_duration_cap",
            "max_move",
        )
        for name in pos_floats:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("lambda_energy", "lambda_time", "margin", "pos_margin", "rel_tol", "rot_length"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.margin >= 0.5:
            raise ValueError(f"margin: must be < 0.5, got {self.margin}")
        if self.min_duration > self.init_duration:
            raise ValueError("min_duration: must not exceed init_duration")
        if not self.init_duration < self.max_duration <= self.max_duration_cap:
            raise ValueError("max_duration: need init_duration < max_duration <= max_duration_cap")
        lo = np.asarray(self.pos_lo, dtype=float)
        hi = np.asarray(self.pos_hi, dtype=float)
        if lo.shape != (len(self.pos_dims),) or hi.shape != lo.shape:
            raise ValueError("pos_lo: pos_lo, pos_hi and pos_dims must have the same length")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError("pos_lo: must be finite and below pos_hi")
        g = np.asarray(self.gripper_range, dtype=float)
        if g.shape != (2,) or not np.all(np.isfinite(g)) or g[0] >= g[1]:
            raise ValueError("gripper_range: must be (lo, hi) with lo < hi")
        for name in ("kappa", "check_samples", "max_iter", "max_pieces", "max_evaluations"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}: must be an int >= 1, got {v!r}")
        if not (isinstance(self.penalty_retries, int) and self.penalty_retries >= 0):
            raise ValueError("penalty_retries: must be an int >= 0")
        if self.time_mode not in ("free", "fixed_total", "fixed"):
            raise ValueError(f"time_mode: must be 'free', 'fixed_total' or 'fixed', got {self.time_mode!r}")
        if self.tail not in ("free", "stop"):
            raise ValueError(f"tail: must be 'free' or 'stop', got {self.tail!r}")
        if self.waypoint_weight is not None:
            w = self.waypoint_weight
            if not (isinstance(w, (int, float)) and math.isfinite(w) and w > 0):
                raise ValueError(f"waypoint_weight: must be None or a finite number > 0, got {w!r}")
        if self.energy_weights is not None:
            ew = np.asarray(self.energy_weights, dtype=float)
            if ew.ndim != 1 or not np.all(np.isfinite(ew)) or np.any(ew < 0):
                raise ValueError("energy_weights: must be a 1-D array of finite values >= 0")

    def default_energy_weights(self, dim: int) -> np.ndarray:
        """1 on position, rot_length² on rot6d (dims 3..8 of the 10-D layout), 0 on the gripper.

        rot_length² makes a rot6d jerk cost what the jerk of a point rot_length from the flange
        costs; the gripper is a command, its timing is not worth slowing the arm for.
        """
        w = np.ones(dim)
        if dim == 10:
            w[3:9] = self.rot_length**2
        gd = self.gripper_dim
        if gd is not None and gd < dim:
            w[gd] = 0.0
        return w

    def limits(self, dim: int):
        """Per-dim limits in step time: (lo, hi, vmax, amax), each (D,), ±inf where unbounded."""
        lo = np.full(dim, -np.inf)
        hi = np.full(dim, np.inf)
        vmax = np.full(dim, np.inf)
        amax = np.full(dim, np.inf)
        for j, d in enumerate(self.pos_dims):
            if d < dim:
                lo[d], hi[d] = self.pos_lo[j], self.pos_hi[j]
                vmax[d] = self.vel_max * self.dt
                amax[d] = self.acc_max * self.dt**2
        gd = self.gripper_dim
        if gd is not None and gd < dim and gd not in self.pos_dims:
            lo[gd], hi[gd] = self.gripper_range
        return lo, hi, vmax, amax


@dataclass
class RefineResult:
    """Outcome of :func:`refine`.

    success: the optimizer finished (converged or reached its iteration cap) with a finite result.
        False: no finite solution was found; the trajectory is then the rest-to-rest fallback
        through the keypoints (see the module docstring), finite but not optimized.
    bounds_ok: the returned trajectory meets every limit at dense samples (SI excess <= 1e-9).
    reason: empty when success and bounds_ok; otherwise what went wrong.
    duration_bounds: (lo, hi) in steps that every piece duration lies in: (T_min, T_max) in
        ``free`` mode, (T_min, ΣT − (N−1)·T_min) in ``fixed_total``, the given ones in ``fixed``.
    """

    success: bool
    bounds_ok: bool
    iterations: int
    evaluations: int
    cost: float
    reason: str
    durations: np.ndarray
    start_gap: float  # ‖keypoints[0] - start position‖ over pos_dims (m)
    max_excess: dict = field(default_factory=dict)  # SI excess per limit kind (0 when met)
    converged: bool = False
    duration_bounds: tuple = (0.0, math.inf)
    work_cap: str = ""  # the cap that ended the solve early ("evaluations"), if any


# ----------------------------------------------------------------------------- time map
def time_map(tau: np.ndarray):
    """GCOPTER's C² map ℝ → ℝ>0 and its derivative: (T, dT/dτ).

    T = ½τ² + τ + 1 for τ > 0 and 1/(½τ² − τ + 1) for τ <= 0, i.e. T(τ) = 1/T(−τ); with
    P = ½|τ|² + |τ| + 1 that is T = P or 1/P, and dT/dτ = (|τ| + 1) or (|τ| + 1)/P².
    """
    tau = np.asarray(tau, dtype=np.float64)
    a = np.abs(tau)
    d = a + 1.0
    p = 0.5 * a * a + d
    pos = tau > 0
    return np.where(pos, p, 1.0 / p), np.where(pos, d, d / (p * p))


def time_map_inverse(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    return np.where(
        t > 1.0, np.sqrt(np.maximum(2.0 * t - 1.0, 0.0)) - 1.0, 1.0 - np.sqrt(np.maximum(2.0 / t - 1.0, 0.0))
    )


def bounded_time_map(tau: np.ndarray, t_min: float, t_max: float):
    """T = t_min + h(φ(τ)) ∈ (t_min, t_max) and dT/dτ, with φ = :func:`time_map` and
    h(u) = uU/(u + U), U = t_max − t_min: C² (φ is, h is smooth on u > 0), ≈ t_min + φ(τ) while
    φ ≪ U, and flat only polynomially (dT/dτ ~ 4U²/τ³) towards t_max, so the optimizer can
    still come back from there."""
    span = t_max - t_min
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        u, du = time_map(tau)  # |τ| beyond ~1e154 overflows to u = inf (T = t_max) or u = 0
        w = span / (u + span)  # h(u) = u·w, h'(u) = w²
        return t_min + np.where(np.isinf(u), span, u * w), w * w * du


def bounded_time_map_inverse(t: np.ndarray, t_min: float, t_max: float) -> np.ndarray:
    """τ with ``bounded_time_map(τ) = t``; t is first clipped just inside (t_min, t_max)."""
    span = t_max - t_min
    eps = min(1e-3, 0.25 * span)
    h = np.clip(np.asarray(t, dtype=np.float64) - t_min, eps, span - eps)
    return time_map_inverse(h * span / (span - h))


# Peak |velocity| and |acceleration| of a rest-to-rest quintic (smoothstep) over distance d in
# time T are 15/8·d/T and 10/√3·d/T²: the durations at which a piece just meets the limits.
_R2R_VEL = 15.0 / 8.0
_R2R_ACC = 10.0 / math.sqrt(3.0)


def duration_bounds(keypoints, params: RefineParams, start=None) -> tuple[float, float]:
    """(T_min, T_max) in steps for the pieces of a free-time refinement of ``keypoints``.

    T_max = clip(slack · max_i T_need,i, max_duration, max_duration_cap), where T_need,i is the
    duration at which piece i, taken rest-to-rest, just meets the v/a limits on its largest
    axis move. Longer pieces than a few times that only ever cost λ_T, so they are never the
    optimum; bounding them keeps M(T) well conditioned at every trial point. ``start``: the
    start position that replaces keypoint 0 (default keypoint 0).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    pts = kp.copy()
    if start is not None:
        pts[0] = np.asarray(start, dtype=np.float64)
    _, _, vmax, amax = params.limits(kp.shape[1])
    lim = np.isfinite(vmax) | np.isfinite(amax)
    need = 0.0
    if lim.any():
        with np.errstate(over="ignore", invalid="ignore"):
            # largest per-piece move on each limited axis (step units); x/inf = 0 where only
            # one of the two limits is set
            d = np.max(np.abs(np.diff(pts[:, lim], axis=0)), axis=0)
            need = max(float(np.max(_R2R_VEL * d / vmax[lim])), float(np.max(np.sqrt(_R2R_ACC * d / amax[lim]))))
    if not math.isfinite(need):  # moves too large to represent: the cap decides
        need = math.inf
    t_max = min(max(params.max_duration, params.max_duration_slack * need), params.max_duration_cap)
    return float(params.min_duration), float(t_max)


# -------------------------------------------------------------------- rest-to-rest pieces
def _rest_to_rest(head: np.ndarray, q: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Quintic pieces through q (N, R) with zero v, a at every piece end; piece 0 starts at head.

    head (3, R) start p, v, a. Returns (N, 6, R). Pieces after the first are smoothsteps, which
    stay between their end values.
    """
    n, r = q.shape
    p0 = np.vstack([head[0:1], q[:-1]])
    v0 = np.zeros((n, r))
    a0 = np.zeros((n, r))
    v0[0], a0[0] = head[1], head[2]
    t = durations[:, None]
    dp = q - p0
    c = np.zeros((n, 6, r))
    c[:, 0] = p0
    c[:, 1] = v0
    c[:, 2] = 0.5 * a0
    c[:, 3] = (20.0 * dp - 12.0 * v0 * t - 3.0 * a0 * t**2) / (2.0 * t**3)
    c[:, 4] = (-30.0 * dp + 16.0 * v0 * t + 3.0 * a0 * t**2) / (2.0 * t**4)
    c[:, 5] = (12.0 * dp - 6.0 * v0 * t - a0 * t**2) / (2.0 * t**5)
    return c


# ----------------------------------------------------------------------------- L-BFGS
def lbfgs(
    fun,
    x0: np.ndarray,
    max_iter: int = 40,
    mem: int = 6,
    rel_tol: float = 1e-6,
    past: int = 3,
    max_ls: int = 16,
    g_tol: float = 1e-10,
    precond=None,
    max_move: float = math.inf,
    max_eval: int | None = None,
):
    """Minimize ``fun(x) -> (f, grad)`` by L-BFGS with a Lewis-Overton weak-Wolfe line search.

    The structure follows LBFGS-Lite as GCOPTER uses it (notes B8): bracketing/bisecting line
    search valid for piecewise-C² costs, cautious pair updates, stop on a relative decrease below
    ``rel_tol`` over ``past`` iterations. Written here because for problems of ~10 variables
    scipy's L-BFGS-B wrapper costs more per iteration than the cost function itself.

    ``precond()``, if given, returns the inverse of a diagonal Hessian estimate at the point of
    the last accepted evaluation; it replaces the scalar initial Hessian sᵀy/yᵀy.

    ``max_move`` caps the first trial of each line search at that ∞-norm of the step. A
    diagonal estimate that misses a stiff term can propose a step orders of magnitude too long;
    bisecting back from it costs evaluations and can strand the search on a plateau of the
    variable map. Expanding beyond the cap (weak-Wolfe doubling) is still allowed.

    ``max_eval`` caps the calls of ``fun`` (the initial point included): when the next call
    would exceed it, the search stops at the last accepted point with "evaluation limit".

    Returns (x, f, iterations, converged, message).
    """
    c1, c2 = 1e-4, 0.9
    x = np.array(x0, dtype=np.float64)
    evals_left = math.inf if max_eval is None else int(max_eval) - 1
    f, g = fun(x)
    if not (math.isfinite(f) and np.all(np.isfinite(g))):
        return x, f, 0, False, "non-finite cost or gradient at the initial point"
    s_hist: list[np.ndarray] = []
    y_hist: list[np.ndarray] = []
    rho_hist: list[float] = []
    f_hist = [f]
    gnorm = math.sqrt(float(g @ g))
    if gnorm <= g_tol:
        return x, f, 0, True, "gradient below tolerance at the initial point"
    hinv = precond() if precond is not None else None
    if hinv is not None:
        d = -hinv * g
        step = 1.0
    else:
        d = -g
        step = 1.0 / gnorm
    it = 0
    restarted = False
    while it < max_iter:
        gd = float(g @ d)
        if not gd < 0.0:  # not a descent direction (or NaN): restart from steepest descent
            s_hist.clear()
            y_hist.clear()
            rho_hist.clear()
            d = -g
            gd = -float(g @ g)
            step = 1.0 / math.sqrt(-gd)
        dmax = float(np.max(np.abs(d)))
        if step * dmax > max_move:
            step = max_move / dmax
        lo, hi = 0.0, math.inf
        accepted = False
        best = None  # best Armijo-satisfying trial, used if the curvature test never passes
        for _ in range(max_ls):
            if evals_left <= 0:
                return x, f, it, False, "evaluation limit"
            evals_left -= 1
            x_new = x + step * d
            f_new, g_new = fun(x_new)
            # A non-finite cost or gradient (e.g. a singular system at the trial point) rejects
            # the step like an Armijo failure: the search bisects back towards x.
            finite = math.isfinite(f_new) and bool(np.all(np.isfinite(g_new)))
            if not finite or f_new > f + c1 * step * gd:
                if finite and lo == 0.0:
                    # Armijo failure with no lower bracket: the minimizer of the quadratic
                    # through f, gd and f_new, kept in [0.1, 0.5]·step. A step 1000× too long
                    # (a stiff penalty the preconditioner misses) then costs ~3 trials, not ~10
                    # bisections.
                    curv = f_new - f - gd * step
                    step_q = -gd * step * step / (2.0 * curv) if curv > 0.0 else 0.5 * step
                    hi = step
                    step = min(max(step_q, 0.1 * step), 0.5 * step)
                    continue
                hi = step
            elif float(g_new @ d) < c2 * gd:
                lo = step
                if best is None or f_new < best[1]:
                    best = (x_new, f_new, g_new)
            else:
                accepted = True
                break
            step = 0.5 * (lo + hi) if hi < math.inf else 2.0 * step
        it += 1
        if not accepted:
            if best is None:
                if (s_hist or precond is not None) and not restarted:
                    # Retry once along the plain gradient with fresh memory.
                    s_hist.clear()
                    y_hist.clear()
                    rho_hist.clear()
                    restarted = True
                    precond = None
                    hinv = None
                    d = -g
                    step = 1.0 / math.sqrt(float(g @ g))
                    continue
                return x, f, it, False, "line search failed"
            x_new, f_new, g_new = best
        s_vec = x_new - x
        y_vec = g_new - g
        x, f, g = x_new, f_new, g_new
        if precond is not None:
            # The last evaluation was the accepted one, so the estimate belongs to x.
            hinv = precond()
        f_hist.append(f)
        sy = float(s_vec @ y_vec)
        if sy > 1e-12 * float(s_vec @ s_vec) * max(1.0, math.sqrt(float(g @ g))):
            if len(s_hist) == mem:
                s_hist.pop(0)
                y_hist.pop(0)
                rho_hist.pop(0)
            s_hist.append(s_vec)
            y_hist.append(y_vec)
            rho_hist.append(1.0 / sy)
        if float(np.max(np.abs(g))) <= g_tol * max(1.0, float(np.max(np.abs(x)))):
            return x, f, it, True, "gradient below tolerance"
        if len(f_hist) > past:
            f_old = f_hist[-1 - past]
            if (f_old - f) <= rel_tol * max(abs(f), 1e-300):
                return x, f, it, True, "relative decrease below tolerance"
        # Two-loop recursion.
        q = -g
        alphas = []
        for s_i, y_i, r_i in zip(reversed(s_hist), reversed(y_hist), reversed(rho_hist)):
            a_i = r_i * float(s_i @ q)
            alphas.append(a_i)
            q = q - a_i * y_i
        if hinv is not None:
            # The diagonal estimate gives the relative scaling; the newest pair its magnitude
            # where it underestimates the curvature (sᵀy < yᵀHy): the preconditioner models the
            # energy only, and a violated limit penalty can be orders of magnitude stiffer.
            # Never scaled up, so where the penalty is off the estimate is used as is.
            q = q * hinv
            if s_hist:
                yhy = float(y_hist[-1] @ (hinv * y_hist[-1]))
                if yhy > 0.0:
                    q = q * min(1.0, 1.0 / (rho_hist[-1] * yhy))
        elif s_hist:
            q = q * (1.0 / (rho_hist[-1] * float(y_hist[-1] @ y_hist[-1])))
        for (s_i, y_i, r_i), a_i in zip(zip(s_hist, y_hist, rho_hist), reversed(alphas)):
            b_i = r_i * float(y_i @ q)
            q = q + (a_i - b_i) * s_i
        d = q
        step = 1.0
    return x, f, it, False, "iteration limit"


# ----------------------------------------------------------------------------- checks
def check_bounds(traj: Trajectory, params: RefineParams, samples_per_piece: int | None = None):
    """Largest SI excess over each limit kind, by dense sampling: dict position/velocity/acceleration.

    Each piece is sampled at ``samples_per_piece`` + 1 evenly spaced points, ends included.
    """
    n_s = samples_per_piece or params.check_samples
    return _excess(np.transpose(traj.coeffs, (0, 2, 1)), traj.durations, params, n_s)


def _sample_basis(n_intervals: int) -> np.ndarray:
    """(3, J, 6): d^r/ds^r s^k at s = j/n_intervals, r = 0..2."""
    frac = np.arange(n_intervals + 1) / n_intervals
    out = np.zeros((3, frac.size, 6))
    for r in range(3):
        for k in range(r, 6):
            out[r, :, k] = math.factorial(k) / math.factorial(k - r) * frac ** (k - r)
    return out


def _excess(c: np.ndarray, t: np.ndarray, params: RefineParams, n_s: int) -> dict:
    """SI excess of the spline with coefficients c (N, 6, D) and durations t over every limit."""
    lo, hi, vmax, amax = params.limits(c.shape[2])
    basis = _sample_basis(n_s)
    pw = t[:, None] ** np.arange(6)
    ct = c * pw[:, :, None]  # value at s·T is Σ_k s^k (c_k T^k); derivative r gains T^-r
    p = basis[0] @ ct
    v = (basis[1] @ ct) / t[:, None, None]
    a = (basis[2] @ ct) / (t * t)[:, None, None]
    with np.errstate(invalid="ignore"):
        ex_p = max(float(np.max(p - hi, initial=0.0)), float(np.max(lo - p, initial=0.0)))
        ex_v = float(np.max(np.abs(v) - vmax, initial=0.0)) / params.dt
        ex_a = float(np.max(np.abs(a) - amax, initial=0.0)) / params.dt**2
    return {"position": ex_p, "velocity": ex_v, "acceleration": ex_a}


# ----------------------------------------------------------------------------- problem
@functools.lru_cache(maxsize=16)
def _penalty_tables(kappa: int):
    """Constant sampling tables for κ intervals per piece (pure; cached).

    frac (J,) sample fractions, trap (J,) trapezoid weights, trap·frac, S (4J, 6) with
    S[r·J + j, k] = d^r/ds^r s^k at s = frac_j for r = 0..3, and S's first 3J rows transposed.
    """
    j = kappa + 1
    frac = np.arange(j) / kappa
    trap = np.ones(j)
    trap[0] = trap[-1] = 0.5
    s_all = np.zeros((4, j, 6))
    for r in range(4):
        for k in range(r, 6):
            s_all[r, :, k] = math.factorial(k) / math.factorial(k - r) * frac ** (k - r)
    s_all = s_all.reshape(4 * j, 6)
    s_t3 = np.ascontiguousarray(s_all[: 3 * j].T)
    out = (frac, trap, trap * frac, s_all, s_t3)
    for arr in out:
        arr.flags.writeable = False
    return out


class _Problem:
    """Cost and gradient of the refinement problem for one chunk (step-time internals)."""

    def __init__(self, keypoints, head, params: RefineParams):
        self.p = params
        k, dim = keypoints.shape
        self.n = n = k - 1
        self.dim = dim
        self.kp = keypoints
        self.head = head
        lo, hi, vmax, amax = params.limits(dim)
        gd = params.gripper_dim
        rest = []
        if params.gripper_rest_to_rest and gd is not None and gd < dim:
            rest = [gd]
        self.rest = np.array(rest, dtype=int)
        self.spl = np.array([d for d in range(dim) if d not in rest], dtype=int)
        self.minco = MincoS3(n, len(self.spl), "free" if params.tail == "free" else "fixed")
        ew = (
            params.default_energy_weights(dim)
            if params.energy_weights is None
            else np.asarray(params.energy_weights, float)
        )
        if ew.shape != (dim,):
            raise ValueError(f"energy_weights: expected length {dim}, got {ew.shape[0]}")
        dtv = params.dt
        # SI scaling of step-time quantities: E_SI = E_step / dt^5, T_SI = dt T_step.
        self.w_energy = params.lambda_energy * ew[self.spl] / dtv**5
        self.fixed_total = params.time_mode == "fixed_total"
        self.fixed = params.time_mode == "fixed"
        self.t_fixed = np.full(n, float(params.init_duration))  # replaced by refine()
        self.t_total = float(n * params.init_duration)  # replaced by refine() from init_durations
        # A fixed total makes λ_T ΣT a constant: drop it.
        self.w_time = 0.0 if (self.fixed_total or self.fixed) else params.lambda_time * dtv
        self.lam_p = params.lambda_penalty
        # Penalty dims: spline dims with any finite limit.
        lo_s, hi_s, vm_s, am_s = lo[self.spl], hi[self.spl], vmax[self.spl], amax[self.spl]
        bounded = np.isfinite(lo_s) | np.isfinite(hi_s) | np.isfinite(vm_s) | np.isfinite(am_s)
        self.pd = np.nonzero(bounded)[0]  # indices into spline dims
        # A slice (a view, no copy) when the penalized dims are contiguous, as with the default.
        if self.pd.size == 0:
            self.pd_sel = None
        elif np.all(np.diff(self.pd) == 1):
            self.pd_sel = slice(int(self.pd[0]), int(self.pd[-1]) + 1)
        else:
            self.pd_sel = self.pd
        m, pm = params.margin, params.pos_margin
        span = hi_s - lo_s
        pm_eff = np.minimum(pm, 0.25 * np.where(np.isfinite(span), span, np.inf))
        hi_m = hi_s - pm_eff
        lo_m = lo_s + pm_eff
        if not (params.waypoint_weight is not None):
            # Hard waypoints inside the box but within the margin cannot move: widen the
            # penalty's box to include them (never beyond the true box), otherwise the penalty
            # would be unavoidable there and would only distort the time allocation.
            pts = np.vstack([keypoints[1:, self.spl], head[0:1, self.spl]])
            hi_m = np.where(pts.max(axis=0) <= hi_s, np.maximum(hi_m, pts.max(axis=0)), hi_m)
            lo_m = np.where(pts.min(axis=0) >= lo_s, np.minimum(lo_m, pts.min(axis=0)), lo_m)
        self.hi_m = hi_m[self.pd]
        self.lo_m = lo_m[self.pd]
        self.vm_m = (vm_s * (1.0 - m))[self.pd]
        self.am_m = (am_s * (1.0 - m))[self.pd]
        inf = np.inf
        center = np.zeros((3, self.pd.size))
        half = np.full((3, self.pd.size), inf)
        both = np.isfinite(self.lo_m) & np.isfinite(self.hi_m)
        center[0] = np.where(both, 0.5 * (self.lo_m + self.hi_m), 0.0)
        half[0] = np.where(both, 0.5 * (self.hi_m - self.lo_m), inf)
        if np.any(np.isfinite(self.lo_m) != np.isfinite(self.hi_m)):
            raise ValueError("pos_lo: one-sided action bounds are not supported")
        half[1] = self.vm_m
        half[2] = self.am_m
        scale = np.ones((3, self.pd.size))
        scale[0] = params.pos_scale
        scale[1] = np.where(np.isfinite(vm_s), vm_s, 1.0)[self.pd]
        scale[2] = np.where(np.isfinite(am_s), am_s, 1.0)[self.pd]
        self.center = center[None, :, None, :]
        self.half = half[None, :, None, :]
        self.inv_scale = (1.0 / scale)[None, :, None, :]
        self.kappa = params.kappa
        self.frac, self.trap, self.trap_frac, self.s_all, self.s_all_t3 = _penalty_tables(params.kappa)
        self.q_fixed = keypoints[1:, self.spl]
        self.head_s = head[:, self.spl]
        self.tail_va = np.zeros((2, len(self.spl)))
        self.soft = params.waypoint_weight is not None
        self.w_q = float(params.waypoint_weight) if self.soft else 0.0
        self.t_min = params.min_duration
        self.t_max = duration_bounds(keypoints, params, head[0])[1]
        self.b_fixed = self.minco.rhs(self.head_s, self.q_fixed, self.tail_va)
        self.n_eval = 0
        if self.soft:
            # Curvature of the jerk energy w.r.t. each waypoint at unit durations (it scales as
            # T^-5): energy of the spline through a unit bump at that waypoint, times 2.
            unit = MincoS3(n, n, self.minco.tail)
            eye = np.eye(n)
            cu = unit.solve(np.zeros((3, n)), eye, np.ones(n), np.zeros((2, n)))
            self.q_curv = 2.0 * energy(cu, np.ones(n))  # (N,)

    def unpack(self, x):
        """Durations T, the chain-rule map of ∂/∂T to ∂/∂τ, and the waypoints.

        Also leaves dT/dτ in ``unpack_dt_dtau`` for the preconditioner.
        """
        n = self.n
        if self.fixed:
            t = self.t_fixed.copy()

            def chain(g):  # the durations are not decision variables
                return np.zeros_like(g)

            self.unpack_dt_dtau = np.zeros(n)
        elif self.fixed_total:
            e = np.exp(x[:n] - np.max(x[:n]))
            u = e / np.sum(e)
            r = self.t_total - n * self.t_min
            t = self.t_min + r * u

            def chain(g):  # dT_i/dτ_j = r u_i (δ_ij − u_j)
                return r * u * (g - float(g @ u))

            self.unpack_dt_dtau = r * u
        else:
            t, dtdtau = bounded_time_map(x[:n], self.t_min, self.t_max)

            def chain(g):
                return g * dtdtau

            self.unpack_dt_dtau = dtdtau
        q = x[n:].reshape(n, len(self.spl)) if self.soft else self.q_fixed
        return t, chain, q

    def penalty(self, c, t):
        """J_P (normalized, before λ_P) and its partials w.r.t. c (N, 6, Dp) and T (N,).

        Every limit is written as |X − center| <= half for X = position, velocity, acceleration,
        so one vectorized hinge covers the box and the symmetric v/a limits. Samples sit at the
        fixed fractions s_j of each piece, so with c̃_k = c_k T^k the r-th derivative there is
        T^-r Σ_k S_r[j, k] c̃_k with a constant matrix S_r: one matmul for all samples.
        Returns (0.0, None, None) when no sample violates a limit.
        """
        n, j = self.n, self.kappa + 1
        pw = np.empty((n, 6))
        pw[:, 0] = 1.0
        pw[:, 1:] = t[:, None]
        np.cumprod(pw, axis=1, out=pw)
        inv = 1.0 / pw[:, 1:4]  # T^-1, T^-2, T^-3
        ct = c * pw[:, :, None]
        vals = (self.s_all @ ct).reshape(n, 4, j, -1)  # (N, 4, J, Dp) before the T^-r scaling
        vals[:, 1:] *= inv[:, :, None, None]
        y = vals[:, :3] - self.center
        x = (np.abs(y) - self.half) * self.inv_scale
        if not (x > 0.0).any():
            return 0.0, None, None
        xp = np.maximum(x, 0.0)
        x2 = xp * xp
        cost_j = (x2 * xp).sum(axis=(1, 3))  # (N, J)
        g = (3.0 * x2) * np.sign(y) * self.inv_scale  # ∂/∂(p, v, a) at each sample, (N, 3, J, Dp)
        wq = self.trap * (t[:, None] / self.kappa)  # (N, J) quadrature weights
        cost = float((wq * cost_j).sum())
        gs = g * wq[:, None, :, None]
        gs[:, 1] *= inv[:, 0, None, None]
        gs[:, 2] *= inv[:, 1, None, None]
        grad_c = (self.s_all_t3 @ gs.reshape(n, 3 * j, -1)) * pw[:, :, None]
        dot = (g * vals[:, 1:]).sum(axis=(1, 3))  # (N, J): sample-time derivative terms
        grad_t = (dot @ self.trap_frac) * (t / self.kappa) + (cost_j @ self.trap) / self.kappa
        return cost, grad_c, grad_t

    def fun(self, x):
        """(cost, gradient) at x; (inf, NaN) where x is infeasible: a singular or non-finite
        solve, or a non-finite cost or gradient. The line search rejects such a step."""
        self.n_eval += 1
        try:
            cost, grad, hdiag, t, dtdtau = self._fun(x)
        except SingularSystemError:
            return math.inf, np.full_like(x, np.nan)
        # Squared norms are finite only if every entry is (a norm past 1e154 is rejected too:
        # no sane point has one); cheaper than np.isfinite on each array.
        if not (
            math.isfinite(cost)
            and math.isfinite(float(grad @ grad))
            and math.isfinite(float(hdiag @ hdiag))
            and math.isfinite(float(dtdtau @ dtdtau))
        ):
            return math.inf, np.full_like(x, np.nan)
        # kept only for finite points, so precond() never sees a rejected trial's values
        self.last_hdiag_t, self.last_t, self.last_dt_dtau = hdiag, t, dtdtau
        return cost, grad

    def _fun(self, x):
        n = self.n
        t, chain, q = self.unpack(x)
        dtdtau = self.unpack_dt_dtau
        if self.soft:
            c = self.minco.solve_rhs(t, self.minco.rhs(self.head_s, q, self.tail_va))
        else:
            c = self.minco.solve_rhs(t, self.b_fixed)
        e_piece, gc, gt = energy_and_grad(c, t, self.w_energy, per_piece=True)
        cost = float(e_piece.sum()) + self.w_time * float(t.sum())
        # Diagonal curvature estimate for the preconditioner: a piece's energy scales roughly as
        # T^-5 along its own duration, so ∂²E/∂T² ≈ 30 E / T². Twice that is used: coupling
        # between neighbouring pieces stiffens the problem, and with the doubled estimate the
        # unit step passes the line search more often (fewer evaluations on the benchmark).
        hdiag = 60.0 * e_piece / (t * t)
        gt += self.w_time
        if self.pd_sel is not None:
            cp, gcp, gtp = self.penalty(c[:, :, self.pd_sel], t)
            if gcp is not None:
                cost += self.lam_p * cp
                gc[:, :, self.pd_sel] += self.lam_p * gcp
                gt += self.lam_p * gtp
        gq, gT, _ = self.minco.propagate_grad(gc, gt)
        if not self.soft:
            return cost, chain(gT), hdiag, t, dtdtau
        grad = np.empty_like(x)
        grad[:n] = chain(gT)
        dq = q - self.q_fixed
        cost += self.w_q * float(np.sum(dq * dq))
        grad[n:] = (gq + 2.0 * self.w_q * dq).ravel()
        return cost, grad, hdiag, t, dtdtau

    def precond(self) -> np.ndarray:
        """Inverse diagonal Hessian estimate at the last evaluated point with a finite cost."""
        h = self.last_hdiag_t * self.last_dt_dtau**2
        h_floor = 1e-3 * max(float(np.max(h)), 1e-12) + 1e-12
        h = 1.0 / np.maximum(h, h_floor)
        if not self.soft:
            return h
        t_mean = float(np.mean(self.last_t))
        hq = 2.0 * self.w_q + self.q_curv[:, None] * self.w_energy[None, :] * t_mean**-5
        return np.concatenate([h, 1.0 / np.maximum(hq, 1e-12).ravel()])

    def build(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Durations (N,) and full coefficients (N, 6, D) at x."""
        t, _, q = self.unpack(x)
        c = np.empty((self.n, 6, self.dim))
        b = self.minco.rhs(self.head_s, q, self.tail_va) if self.soft else self.b_fixed
        c[:, :, self.spl] = self.minco.solve_rhs(t, b)
        if self.rest.size:
            c[:, :, self.rest] = _rest_to_rest(self.head[:, self.rest], self.kp[1:, self.rest], t)
        return t, c


def _validate(keypoints, start_pva, t0, init_durations, max_duration):
    kp = np.asarray(keypoints, dtype=np.float64) if keypoints is not None else None
    if kp is None or kp.ndim != 2:
        raise ValueError(f"keypoints: expected a (K, D) array, got shape {None if kp is None else kp.shape}")
    if kp.shape[0] < 2:
        raise ValueError(f"keypoints: need at least 2 keypoints, got {kp.shape[0]}")
    if kp.shape[1] < 1:
        raise ValueError("keypoints: dimension axis is empty")
    if not np.all(np.isfinite(kp)):
        raise ValueError("keypoints: contains NaN or Inf")
    if start_pva is None:
        head = np.zeros((3, kp.shape[1]))
        head[0] = kp[0]
    else:
        head = np.asarray(start_pva, dtype=np.float64)
        if head.shape != (3, kp.shape[1]):
            raise ValueError(f"start_pva: expected shape (3, {kp.shape[1]}) (p, v, a in step time), got {head.shape}")
        if not np.all(np.isfinite(head)):
            raise ValueError("start_pva: contains NaN or Inf")
    try:
        t0f = float(t0)
    except (TypeError, ValueError):
        raise ValueError(f"t0: expected a real number, got {t0!r}") from None
    if not math.isfinite(t0f):
        raise ValueError("t0: must be finite")
    durs = None
    if init_durations is not None:
        durs = np.asarray(init_durations, dtype=np.float64)
        if durs.shape != (kp.shape[0] - 1,):
            raise ValueError(f"init_durations: expected shape ({kp.shape[0] - 1},), got {durs.shape}")
        if not np.all(np.isfinite(durs)):
            raise ValueError("init_durations: contains NaN or Inf")
        if np.any(durs <= 0) or np.any(durs > max_duration):
            raise ValueError(
                f"init_durations: every duration must be > 0 and <= params.max_duration_cap ({max_duration:g} steps)"
            )
    return kp, head, t0f, durs


def refine(
    keypoints, start_pva=None, params: RefineParams | None = None, t0: float = 0.0, init_durations=None
) -> tuple[Trajectory, RefineResult]:
    """Refine one chunk. See the module docstring.

    keypoints : (K, D) actions for steps t0 .. t0+K-1 (K >= 2).
    start_pva : (3, D) position, velocity, acceleration at step t0, derivatives in step time (as
        ``Trajectory.evaluate(t0, order)`` returns them). None: at rest at keypoints[0].
    params : :class:`RefineParams`.
    t0 : absolute step time of the splice; the returned trajectory starts there.
    init_durations : (K-1,) initial piece durations in steps (default params.init_duration each).
    """
    params = RefineParams() if params is None else params
    if not isinstance(params, RefineParams):
        raise ValueError(f"params: expected RefineParams, got {type(params).__name__}")
    kp, head, t0f, durs = _validate(keypoints, start_pva, t0, init_durations, params.max_duration_cap)
    if kp.shape[0] - 1 > params.max_pieces:
        raise WorkCapExceeded("pieces", kp.shape[0] - 1, params.max_pieces)
    prob = _Problem(kp, head, params)
    n = prob.n
    if durs is None:
        durs = np.full(n, params.init_duration)
    if prob.fixed:
        prob.t_fixed = durs.copy()
        x = np.zeros(n)
        bounds = (float(durs.min()), float(durs.max()))
    elif prob.fixed_total:
        prob.t_total = float(np.sum(durs))
        if prob.t_total <= n * params.min_duration:
            raise ValueError("init_durations: total must exceed (K-1) * params.min_duration in fixed_total mode")
        x = np.log(np.maximum(durs - params.min_duration, 1e-9))
        bounds = (params.min_duration, prob.t_total - (n - 1) * params.min_duration)
    else:
        x = bounded_time_map_inverse(durs, prob.t_min, prob.t_max)
        bounds = (prob.t_min, prob.t_max)
    if prob.soft:
        x = np.concatenate([x, prob.q_fixed.ravel()])
    with np.errstate(all="ignore"):
        t_init = prob.unpack(x)[0]  # the fallback's durations: the initial guess, within bounds
    pdims = [d for d in params.pos_dims if d < kp.shape[1]]
    start_gap = float(np.linalg.norm(kp[0, pdims] - head[0, pdims])) if pdims else 0.0

    iterations = 0
    converged = False
    reason = ""
    work_cap = ""
    cost = float("nan")
    lam0 = prob.lam_p
    t = c = None  # the best finite solution so far
    excess = None  # of (t, c)
    # fixed durations and hard waypoints leave nothing to optimize: the spline is the solve itself
    attempts = 0 if (prob.fixed and not prob.soft) else params.penalty_retries + 1
    if attempts == 0:
        with np.errstate(all="ignore"):
            f0 = prob.fun(x)[0]
            built = _build_finite(prob, x) if math.isfinite(f0) else None
        if built is None:
            reason = "MINCO system singular or non-finite at the given durations"
        else:
            t, c = built
            cost = float(f0)
            converged = True
    for attempt in range(attempts):
        evals_left = params.max_evaluations - prob.n_eval
        if evals_left < 2:  # the start point and one trial
            work_cap = "evaluations"
            break
        prob.lam_p = lam0 * (10.0**attempt)
        # A retry is for the penalty alone, which is a small part of a cost that soft waypoints
        # dominate: the relative-decrease stop tightens with λ_P, or it ends the retry before
        # the limits are met.
        rel_tol = params.rel_tol * 0.1**attempt
        # overflow at a trial point shows up as a non-finite cost, which fun() rejects
        with np.errstate(all="ignore"):
            x_new, f_new, nit, conv, msg = lbfgs(
                prob.fun,
                x,
                max_iter=params.max_iter,
                rel_tol=rel_tol,
                past=2,
                precond=prob.precond,
                max_move=params.max_move,
                max_eval=evals_left,
            )
        iterations += nit
        if msg == "evaluation limit":
            work_cap = "evaluations"
        built = None
        if np.all(np.isfinite(x_new)) and math.isfinite(f_new):
            with np.errstate(all="ignore"):
                built = _build_finite(prob, x_new)
        if built is None:
            # keep the previous attempt's solution, if any (it is flagged by bounds_ok)
            if t is None:
                reason = f"optimizer found no finite solution ({msg})"
            break
        x, cost, converged = x_new, f_new, conv
        t, c = built
        with np.errstate(all="ignore"):
            excess = _excess(c, t, params, params.check_samples)
        if all(v <= 1e-9 for v in excess.values()):
            break
    success = t is not None
    if not success:
        t, c = t_init, _fallback_coeffs(head, kp, t_init)
        reason += "; the trajectory is the rest-to-rest fallback through the keypoints"
        excess = None
    if excess is None:
        with np.errstate(all="ignore"):
            excess = _excess(c, t, params, params.check_samples)
    traj = Trajectory(t0=t0f, durations=t, coeffs=np.transpose(c, (0, 2, 1)))
    bounds_ok = all(v <= 1e-9 for v in excess.values())
    if success and not bounds_ok:
        reason = _infeasibility_reason(kp, head, params, excess, prob.soft)
    return traj, RefineResult(
        success=success,
        bounds_ok=bounds_ok,
        iterations=iterations,
        evaluations=prob.n_eval,
        cost=cost,
        reason=reason,
        durations=np.array(traj.durations),
        start_gap=start_gap,
        max_excess=excess,
        converged=converged,
        duration_bounds=(float(bounds[0]), float(bounds[1])),
        work_cap=work_cap,
    )


def _build_finite(prob: "_Problem", x):
    """prob.build(x), or None where the solve is singular or its result not finite."""
    try:
        t, c = prob.build(x)
    except SingularSystemError:
        return None
    cf = c.ravel()
    # t comes from the bounded map or is given; a squared norm is finite iff every entry is
    # (or the coefficients exceed 1e154, which is no trajectory either)
    if not (math.isfinite(float(t @ t)) and float(t.min()) > 0 and math.isfinite(float(cf @ cf))):
        return None
    return t, c


def _fallback_coeffs(head, kp, t) -> np.ndarray:
    """(N, 6, D) rest-to-rest quintics through keypoints 1.. from the start state: finite and C²
    at the splice without any solve; piecewise constant if even that overflows."""
    with np.errstate(all="ignore"):
        c = _rest_to_rest(head, kp[1:], t)
    if np.all(np.isfinite(c)):
        return c
    c = np.zeros_like(c)
    c[:, 0] = np.vstack([head[0:1], kp[1:-1]])
    return c


def _infeasibility_reason(kp, head, params, excess, soft) -> str:
    lo, hi, vmax, amax = params.limits(kp.shape[1])
    parts = []
    if not soft:
        outside = np.nonzero(np.any((kp[1:] > hi) | (kp[1:] < lo), axis=1))[0]
        if outside.size:
            parts.append(
                f"keypoints {list((outside + 1).tolist())} lie outside the action bounds "
                "(hard waypoints cannot be moved)"
            )
    if np.any(head[0] > hi) or np.any(head[0] < lo):
        parts.append("start position lies outside the action bounds")
    if np.any(np.abs(head[1]) > vmax):
        parts.append("start velocity exceeds the velocity limit")
    if np.any(np.abs(head[2]) > amax):
        parts.append("start acceleration exceeds the acceleration limit")
    worst = ", ".join(f"{k} by {v:.3g}" for k, v in excess.items() if v > 1e-9)
    parts.append(f"limits exceeded after refinement: {worst}")
    return "; ".join(parts)
