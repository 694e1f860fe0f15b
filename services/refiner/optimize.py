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
  chunk's first action was from the committed state (this gap is what CON measures).
- **Tail.** ``tail="free"`` (default): end velocity and acceleration are free, which gives the
  natural minimum-jerk end conditions jerk = snap = 0. The next chunk splices in before the end
  of this one, so forcing a stop there would only slow the motion down. ``tail="stop"`` forces
  zero end velocity and acceleration.
- **Durations.** T_i = T_min + φ(τ_i) with GCOPTER's C² map φ: ℝ → ℝ>0 (notes B5); the
  optimizer works on τ. T_min (default 0.5 steps) keeps durations away from 0: without it a pause
  (repeated keypoints, zero energy) would be squeezed towards zero time by λ_T.
- **Repeated keypoints** are legal (a robot that pauses) and give a valid trajectory: the linear
  system M(T) is non-singular for any T > 0 whatever the waypoints are, and T_min prevents the
  time collapse. Zero or negative durations and NaN/Inf input raise ``ValueError``.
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

Softened waypoints (``waypoint_weight`` set): the waypoints q_1..q_{K-1} become decision
variables with the extra cost w Σ‖q_i − a_i‖² (SI units). The refined trajectory then no longer
passes exactly through the chunk's actions: ISJ goes down (the spline need not follow the
policy's sample noise) while the trajectory deviates from the chunk by roughly (energy gradient)/w.
CON measured against the raw chunk grows by that deviation; at the splice itself continuity is
unchanged (the start state is always exact). As w → ∞ it recovers the hard problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from common.trajectory import Trajectory
from services.refiner.minco import MincoS3, energy, energy_grad

__all__ = ["RefineParams", "RefineResult", "refine", "time_map", "time_map_inverse", "check_bounds"]

DEFAULT_POS_LO = (0.25, -0.45, 0.02)
DEFAULT_POS_HI = (0.80, 0.45, 0.60)


@dataclass(frozen=True)
class RefineParams:
    """Weights, limits and solver settings. Limits are SI (m, m/s, m/s²)."""

    lambda_energy: float = 1.0          # λ_E on ∫‖jerk‖² (SI)
    lambda_time: float = 100.0          # λ_T on total duration (s)
    lambda_penalty: float = 1.0e4       # λ_P on the normalized limit penalty
    dt: float = 0.1                     # seconds per step
    pos_lo: tuple = DEFAULT_POS_LO      # workspace box on dims pos_dims
    pos_hi: tuple = DEFAULT_POS_HI
    pos_dims: tuple = (0, 1, 2)
    vel_max: float = 0.6                # per axis on pos_dims
    acc_max: float = 3.0                # per axis on pos_dims
    gripper_dim: int | None = 9         # used only when dim > gripper_dim
    gripper_range: tuple = (0.0, 1.0)
    gripper_rest_to_rest: bool = True
    energy_weights: tuple | None = None  # (D,) weights of each dim's jerk energy; default ones
    pos_scale: float = 0.01             # m; normalizes box violations
    margin: float = 0.03                # fraction of v/a limits held back inside the penalty
    pos_margin: float = 0.002           # m held back inside the box in the penalty
    kappa: int = 8                      # penalty samples per piece (κ intervals)
    check_samples: int = 32             # samples per piece for the final bounds check
    init_duration: float = 1.0          # steps, initial guess for every piece
    min_duration: float = 0.5           # steps, T_min of the duration map
    max_iter: int = 40                  # L-BFGS iterations per solve
    rel_tol: float = 1e-6               # relative cost decrease to stop
    tail: str = "free"                  # "free" or "stop"
    waypoint_weight: float | None = None  # None: hard waypoints; else soft with this weight
    penalty_retries: int = 2

    def __post_init__(self) -> None:
        pos_floats = ("lambda_penalty", "dt", "vel_max", "acc_max", "pos_scale", "init_duration",
                      "min_duration")
        for name in pos_floats:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("lambda_energy", "lambda_time", "margin", "pos_margin", "rel_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.margin >= 0.5:
            raise ValueError(f"margin: must be < 0.5, got {self.margin}")
        if self.min_duration > self.init_duration:
            raise ValueError("min_duration: must not exceed init_duration")
        lo = np.asarray(self.pos_lo, dtype=float)
        hi = np.asarray(self.pos_hi, dtype=float)
        if lo.shape != (len(self.pos_dims),) or hi.shape != lo.shape:
            raise ValueError("pos_lo: pos_lo, pos_hi and pos_dims must have the same length")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError("pos_lo: must be finite and below pos_hi")
        g = np.asarray(self.gripper_range, dtype=float)
        if g.shape != (2,) or not np.all(np.isfinite(g)) or g[0] >= g[1]:
            raise ValueError("gripper_range: must be (lo, hi) with lo < hi")
        for name in ("kappa", "check_samples", "max_iter"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}: must be an int >= 1, got {v!r}")
        if not (isinstance(self.penalty_retries, int) and self.penalty_retries >= 0):
            raise ValueError("penalty_retries: must be an int >= 0")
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
                amax[d] = self.acc_max * self.dt ** 2
        gd = self.gripper_dim
        if gd is not None and gd < dim and gd not in self.pos_dims:
            lo[gd], hi[gd] = self.gripper_range
        return lo, hi, vmax, amax


@dataclass
class RefineResult:
    """Outcome of :func:`refine`.

    success: the optimizer finished (converged or reached its iteration cap) with a finite result.
    bounds_ok: the final trajectory meets every limit at dense samples (SI excess <= 1e-9).
    reason: empty when success and bounds_ok; otherwise what went wrong.
    """

    success: bool
    bounds_ok: bool
    iterations: int
    evaluations: int
    cost: float
    reason: str
    durations: np.ndarray
    start_gap: float                    # ‖keypoints[0] - start position‖ over pos_dims (m)
    max_excess: dict = field(default_factory=dict)  # SI excess per limit kind (0 when met)
    converged: bool = False


# ----------------------------------------------------------------------------- time map
def time_map(tau: np.ndarray):
    """GCOPTER's C² map ℝ → ℝ>0 and its derivative: (T, dT/dτ)."""
    tau = np.asarray(tau, dtype=np.float64)
    pos = tau > 0
    den = 0.5 * tau * tau - tau + 1.0
    t_neg = 1.0 / den
    t = np.where(pos, 0.5 * tau * tau + tau + 1.0, t_neg)
    dt = np.where(pos, tau + 1.0, (1.0 - tau) * t_neg * t_neg)
    return t, dt


def time_map_inverse(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    return np.where(t > 1.0, np.sqrt(np.maximum(2.0 * t - 1.0, 0.0)) - 1.0,
                    1.0 - np.sqrt(np.maximum(2.0 / t - 1.0, 0.0)))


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
    c[:, 3] = (20.0 * dp - 12.0 * v0 * t - 3.0 * a0 * t ** 2) / (2.0 * t ** 3)
    c[:, 4] = (-30.0 * dp + 16.0 * v0 * t + 3.0 * a0 * t ** 2) / (2.0 * t ** 4)
    c[:, 5] = (12.0 * dp - 6.0 * v0 * t - a0 * t ** 2) / (2.0 * t ** 5)
    return c


# ----------------------------------------------------------------------------- checks
def check_bounds(traj: Trajectory, params: RefineParams, samples_per_piece: int | None = None):
    """Largest SI excess over each limit kind, by dense sampling: dict position/velocity/acceleration."""
    n_s = samples_per_piece or params.check_samples
    lo, hi, vmax, amax = params.limits(traj.dim)
    frac = np.linspace(0.0, 1.0, n_s + 1)
    knots = np.concatenate([[0.0], np.cumsum(traj.durations)])
    ts = traj.t0 + (knots[:-1, None] + traj.durations[:, None] * frac[None, :]).ravel()
    p = traj.evaluate(ts, 0)
    v = traj.evaluate(ts, 1)
    a = traj.evaluate(ts, 2)
    with np.errstate(invalid="ignore"):
        ex_p = np.max(np.maximum(np.nan_to_num(p - hi, nan=0.0, neginf=0.0),
                                 np.nan_to_num(lo - p, nan=0.0, neginf=0.0)), initial=0.0)
        ex_v = np.max(np.nan_to_num(np.abs(v) - vmax, neginf=0.0), initial=0.0) / params.dt
        ex_a = np.max(np.nan_to_num(np.abs(a) - amax, neginf=0.0), initial=0.0) / params.dt ** 2
    return {"position": float(max(ex_p, 0.0)), "velocity": float(max(ex_v, 0.0)),
            "acceleration": float(max(ex_a, 0.0))}


# ----------------------------------------------------------------------------- problem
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
        ew = np.ones(dim) if params.energy_weights is None else np.asarray(params.energy_weights, float)
        if ew.shape != (dim,):
            raise ValueError(f"energy_weights: expected length {dim}, got {ew.shape[0]}")
        dtv = params.dt
        # SI scaling of step-time quantities: E_SI = E_step / dt^5, T_SI = dt T_step.
        self.w_energy = params.lambda_energy * ew[self.spl] / dtv ** 5
        self.w_time = params.lambda_time * dtv
        self.lam_p = params.lambda_penalty
        # Penalty dims: spline dims with any finite limit.
        lo_s, hi_s, vm_s, am_s = lo[self.spl], hi[self.spl], vmax[self.spl], amax[self.spl]
        bounded = np.isfinite(lo_s) | np.isfinite(hi_s) | np.isfinite(vm_s) | np.isfinite(am_s)
        self.pd = np.nonzero(bounded)[0]  # indices into spline dims
        m, pm = params.margin, params.pos_margin
        span = hi_s - lo_s
        pm_eff = np.minimum(pm, 0.25 * np.where(np.isfinite(span), span, np.inf))
        self.hi_m = (hi_s - pm_eff)[self.pd]
        self.lo_m = (lo_s + pm_eff)[self.pd]
        self.vm_m = (vm_s * (1.0 - m))[self.pd]
        self.am_m = (am_s * (1.0 - m))[self.pd]
        self.s_p = params.pos_scale
        self.s_v = np.where(np.isfinite(vm_s), vm_s, 1.0)[self.pd]
        self.s_a = np.where(np.isfinite(am_s), am_s, 1.0)[self.pd]
        kap = params.kappa
        self.kappa = kap
        self.frac = np.arange(kap + 1) / kap
        w = np.ones(kap + 1)
        w[0] = w[-1] = 0.5
        self.trap = w
        fall = np.zeros((4, 6))
        for r in range(4):
            for kk in range(r, 6):
                fall[r, kk] = math.factorial(kk) / math.factorial(kk - r)
        self.fall = fall
        self.q_fixed = keypoints[1:, self.spl]
        self.head_s = head[:, self.spl]
        self.tail_va = np.zeros((2, len(self.spl)))
        self.soft = params.waypoint_weight is not None
        self.w_q = float(params.waypoint_weight) if self.soft else 0.0
        self.t_min = params.min_duration
        self.n_eval = 0

    def unpack(self, x):
        n = self.n
        t, dtdtau = time_map(x[:n])
        t = t + self.t_min
        q = x[n:].reshape(n, len(self.spl)) if self.soft else self.q_fixed
        return t, dtdtau, q

    def penalty(self, c, t):
        """J_P (normalized, unweighted by λ_P) and its partials w.r.t. c (N,6,Dp) and T (N,)."""
        n, kap = self.n, self.kappa
        j = kap + 1
        ts = t[:, None] * self.frac[None, :]  # (N, J)
        pw = np.empty((n, j, 6))
        pw[..., 0] = 1.0
        for k in range(1, 6):
            pw[..., k] = pw[..., k - 1] * ts
        # Basis for value, vel, acc, jerk stacked: (N, 4J, 6)
        basis = np.zeros((n, 4, j, 6))
        basis[:, 0] = pw
        f = self.fall
        basis[:, 1, :, 1:] = pw[..., :5] * f[1, 1:]
        basis[:, 2, :, 2:] = pw[..., :4] * f[2, 2:]
        basis[:, 3, :, 3:] = pw[..., :3] * f[3, 3:]
        basis = basis.reshape(n, 4 * j, 6)
        vals = (basis @ c).reshape(n, 4, j, -1)
        pos, vel, acc, jer = vals[:, 0], vals[:, 1], vals[:, 2], vals[:, 3]

        def hinge(x):
            xp = np.maximum(x, 0.0)
            x2 = xp * xp
            return x2 * xp, 3.0 * x2

        fh, dh = hinge((pos - self.hi_m) / self.s_p)
        fl, dl = hinge((self.lo_m - pos) / self.s_p)
        fv1, dv1 = hinge((vel - self.vm_m) / self.s_v)
        fv2, dv2 = hinge((-vel - self.vm_m) / self.s_v)
        fa1, da1 = hinge((acc - self.am_m) / self.s_a)
        fa2, da2 = hinge((-acc - self.am_m) / self.s_a)
        cost_j = (fh + fl + fv1 + fv2 + fa1 + fa2).sum(axis=2)  # (N, J)
        gp = (dh - dl) / self.s_p
        gv = (dv1 - dv2) / self.s_v
        ga = (da1 - da2) / self.s_a
        wq = self.trap[None, :] * (t[:, None] / kap)  # (N, J)
        cost = float(np.sum(wq * cost_j))
        g = np.stack([gp, gv, ga], axis=1) * wq[:, None, :, None]  # (N, 3, J, Dp)
        grad_c = np.swapaxes(basis[:, : 3 * j], 1, 2) @ g.reshape(n, 3 * j, -1)
        dot = np.sum(gp * vel + gv * acc + ga * jer, axis=2)  # (N, J)
        grad_t = (self.trap[None, :] * self.frac[None, :] * dot).sum(axis=1) * (t / kap) \
            + (self.trap[None, :] * cost_j).sum(axis=1) / kap
        return cost, grad_c, grad_t

    def fun(self, x):
        self.n_eval += 1
        n = self.n
        t, dtdtau, q = self.unpack(x)
        c = self.minco.solve(self.head_s, q, t, self.tail_va)
        e = energy(c, t)
        cost = float(e @ self.w_energy) + self.w_time * float(t.sum())
        gc, gt = energy_grad(c, t, self.w_energy)
        gt = gt + self.w_time
        if self.pd.size:
            cp, gcp, gtp = self.penalty(c[:, :, self.pd], t)
            cost += self.lam_p * cp
            gc[:, :, self.pd] += self.lam_p * gcp
            gt = gt + self.lam_p * gtp
        gq, gT, _ = self.minco.propagate_grad(gc, gt)
        grad = np.empty_like(x)
        grad[:n] = gT * dtdtau
        if self.soft:
            dq = q - self.q_fixed
            cost += self.w_q * float(np.sum(dq * dq))
            grad[n:] = (gq + 2.0 * self.w_q * dq).ravel()
        return cost, grad

    def build(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Durations (N,) and full coefficients (N, 6, D) at x."""
        t, _, q = self.unpack(x)
        c = np.empty((self.n, 6, self.dim))
        c[:, :, self.spl] = self.minco.solve(self.head_s, q, t, self.tail_va)
        if self.rest.size:
            c[:, :, self.rest] = _rest_to_rest(self.head[:, self.rest], self.kp[1:, self.rest], t)
        return t, c


def _validate(keypoints, start_pva, t0, init_durations):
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
            raise ValueError(f"start_pva: expected shape (3, {kp.shape[1]}) (p, v, a in step time), "
                             f"got {head.shape}")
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
        if np.any(durs <= 0):
            raise ValueError("init_durations: every duration must be > 0")
    return kp, head, t0f, durs


def refine(keypoints, start_pva=None, params: RefineParams | None = None, t0: float = 0.0,
           init_durations=None) -> tuple[Trajectory, RefineResult]:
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
    kp, head, t0f, durs = _validate(keypoints, start_pva, t0, init_durations)
    prob = _Problem(kp, head, params)
    n = prob.n
    if durs is None:
        durs = np.full(n, params.init_duration)
    t_init = np.maximum(durs - params.min_duration, 1e-3)
    x = time_map_inverse(t_init)
    if prob.soft:
        x = np.concatenate([x, prob.q_fixed.ravel()])
    pdims = [d for d in params.pos_dims if d < kp.shape[1]]
    start_gap = float(np.linalg.norm(kp[0, pdims] - head[0, pdims])) if pdims else 0.0

    iterations = 0
    success = True
    converged = False
    reason = ""
    cost = float("nan")
    lam0 = prob.lam_p
    excess = {}
    traj = None
    for attempt in range(params.penalty_retries + 1):
        prob.lam_p = lam0 * (10.0 ** attempt)
        res = minimize(prob.fun, x, jac=True, method="L-BFGS-B",
                       options={"maxiter": params.max_iter, "maxcor": 10, "ftol": params.rel_tol,
                                "gtol": 1e-9, "maxls": 20})
        iterations += int(res.nit)
        x_new = np.asarray(res.x, dtype=np.float64)
        if np.all(np.isfinite(x_new)) and np.isfinite(res.fun):
            x = x_new
            cost = float(res.fun)
            converged = bool(res.success)
            success = True
            reason = ""
        else:
            success = False
            reason = f"optimizer returned a non-finite result ({res.message})"
            break
        t, c = prob.build(x)
        traj = Trajectory(t0=t0f, durations=t, coeffs=np.transpose(c, (0, 2, 1)))
        excess = check_bounds(traj, params)
        if all(v <= 1e-9 for v in excess.values()):
            break
    if traj is None:
        t, c = prob.build(x)
        traj = Trajectory(t0=t0f, durations=t, coeffs=np.transpose(c, (0, 2, 1)))
        excess = check_bounds(traj, params)
    bounds_ok = all(v <= 1e-9 for v in excess.values())
    if success and not bounds_ok:
        reason = _infeasibility_reason(kp, head, params, excess, prob.soft)
    return traj, RefineResult(success=success, bounds_ok=bounds_ok, iterations=iterations,
                              evaluations=prob.n_eval, cost=cost, reason=reason,
                              durations=np.array(traj.durations), start_gap=start_gap,
                              max_excess=excess, converged=converged)


def _infeasibility_reason(kp, head, params, excess, soft) -> str:
    lo, hi, vmax, amax = params.limits(kp.shape[1])
    parts = []
    if not soft:
        outside = np.nonzero(np.any((kp[1:] > hi) | (kp[1:] < lo), axis=1))[0]
        if outside.size:
            parts.append(f"keypoints {list((outside + 1).tolist())} lie outside the action bounds "
                         "(hard waypoints cannot be moved)")
    if np.any(head[0] > hi) or np.any(head[0] < lo):
        parts.append("start position lies outside the action bounds")
    if np.any(np.abs(head[1]) > vmax):
        parts.append("start velocity exceeds the velocity limit")
    if np.any(np.abs(head[2]) > amax):
        parts.append("start acceleration exceeds the acceleration limit")
    worst = ", ".join(f"{k} by {v:.3g}" for k, v in excess.items() if v > 1e-9)
    parts.append(f"limits exceeded after refinement: {worst}")
    return "; ".join(parts)
