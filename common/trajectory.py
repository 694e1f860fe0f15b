"""Piecewise-polynomial trajectories in step time.

A :class:`Trajectory` is the continuous action trajectory the refiner sends and the executor
follows. Time is *step time*: 1.0 = one action period Δt (0.1 s by default), and ``t0`` is on the
executor's step clock. Derivatives returned by :meth:`Trajectory.evaluate` are with respect to
step time; divide by ``Δt**order`` for SI units.

Piece ``i`` covers local time ``τ ∈ [0, durations[i]]`` and its value in dimension ``d`` is
``Σ_k coeffs[i, d, k] τ**k`` (lowest power first, degree <= 5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

__all__ = ["Trajectory", "N_COEFFS", "plan_pva", "command_pva"]

N_COEFFS = 6  # quintic pieces: powers 0..5

# Falling factorials k!/(k-r)! for derivative order r, power k (zero where k < r).
_FALL = np.zeros((4, N_COEFFS))
for _r in range(4):
    for _k in range(_r, N_COEFFS):
        _FALL[_r, _k] = math.factorial(_k) / math.factorial(_k - _r)


def _shift(coeffs: np.ndarray, s: float) -> np.ndarray:
    """Coefficients (..., N_COEFFS) of τ ↦ p(τ + s), for p given by ``coeffs`` (lowest power first)."""
    out = np.zeros_like(coeffs)
    for j in range(N_COEFFS):
        for k in range(j, N_COEFFS):
            out[..., j] += coeffs[..., k] * math.comb(k, j) * s ** (k - j)
    return out


def _as_float_array(value, name: str, ndim: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert to a float array ({exc})") from None
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


@dataclass(frozen=True)
class Trajectory:
    """Immutable piecewise polynomial; see the module docstring for conventions.

    ``coeffs`` may be given with fewer than 6 powers (e.g. cubic pieces); it is zero-padded to 6.
    Arrays are copied and made read-only.
    """

    t0: float
    durations: np.ndarray
    coeffs: np.ndarray
    # Piece start times relative to t0, (N+1,), last = total duration.
    _knots: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            t0 = float(self.t0)
        except (TypeError, ValueError):
            raise ValueError(f"t0: expected a real number, got {self.t0!r}") from None
        if not math.isfinite(t0):
            raise ValueError("t0: must be finite")
        durations = _as_float_array(self.durations, "durations", 1)
        if durations.size == 0:
            raise ValueError("durations: need at least one piece")
        if np.any(durations <= 0.0):
            raise ValueError("durations: every piece duration must be > 0")
        coeffs = _as_float_array(self.coeffs, "coeffs", 3)
        if coeffs.shape[0] != durations.shape[0]:
            raise ValueError(
                f"coeffs: first axis ({coeffs.shape[0]}) must equal the number of durations ({durations.shape[0]})"
            )
        if coeffs.shape[1] < 1:
            raise ValueError("coeffs: dimension axis is empty")
        if not 1 <= coeffs.shape[2] <= N_COEFFS:
            raise ValueError(f"coeffs: last axis must hold 1..{N_COEFFS} powers, got {coeffs.shape[2]}")
        if coeffs.shape[2] < N_COEFFS:
            pad = np.zeros(coeffs.shape[:2] + (N_COEFFS - coeffs.shape[2],))
            coeffs = np.concatenate([coeffs, pad], axis=2)
        knots = np.concatenate([[0.0], np.cumsum(durations)])
        for arr in (durations, coeffs, knots):
            arr.flags.writeable = False
        object.__setattr__(self, "t0", t0)
        object.__setattr__(self, "durations", durations)
        object.__setattr__(self, "coeffs", coeffs)
        object.__setattr__(self, "_knots", knots)

    # ------------------------------------------------------------------ derived
    @property
    def n_pieces(self) -> int:
        return int(self.durations.shape[0])

    @property
    def dim(self) -> int:
        return int(self.coeffs.shape[1])

    @property
    def duration(self) -> float:
        return float(self._knots[-1])

    @property
    def t_end(self) -> float:
        return self.t0 + float(self._knots[-1])

    # --------------------------------------------------------------- evaluation
    def evaluate(self, t, order: int = 0) -> np.ndarray:
        """Value (order 0) or derivative (1..3, w.r.t. step time) at absolute step time(s) ``t``.

        ``t`` scalar -> (D,); ``t`` (M,) -> (M, D). Times outside [t0, t_end] are clamped to the
        nearest end, so the value is held and derivatives are those at that end.
        """
        if order not in (0, 1, 2, 3):
            raise ValueError(f"order: must be 0, 1, 2 or 3, got {order!r}")
        tt = np.asarray(t, dtype=np.float64)
        scalar = tt.ndim == 0
        if tt.ndim > 1:
            raise ValueError(f"t: expected a scalar or 1-D array, got shape {tt.shape}")
        if not np.all(np.isfinite(tt)):
            raise ValueError("t: contains NaN or Inf")
        rel = np.clip(np.atleast_1d(tt) - self.t0, 0.0, self._knots[-1])
        idx = np.searchsorted(self._knots, rel, side="right") - 1
        np.clip(idx, 0, self.n_pieces - 1, out=idx)
        tau = rel - self._knots[idx]
        c = self.coeffs[idx]  # (M, D, 6)
        fall = _FALL[order]
        # Horner over the powers that survive differentiation.
        out = c[:, :, N_COEFFS - 1] * fall[N_COEFFS - 1]
        tau_col = tau[:, None]
        for k in range(N_COEFFS - 2, order - 1, -1):
            out = out * tau_col + c[:, :, k] * fall[k]
        return out[0] if scalar else out

    def evaluate_pva(self, t: float) -> np.ndarray:
        """Position, velocity and acceleration (step time) at scalar ``t`` as (3, D)."""
        return np.stack([self.evaluate(float(t), order) for order in range(3)])

    def sample_steps(self) -> np.ndarray:
        """Values at the integer steps ceil(t0) .. floor(t_end), (K, D)."""
        return self.evaluate(self.step_times())

    def step_times(self) -> np.ndarray:
        """The integer step times covered by the trajectory (float array)."""
        eps = 1e-9
        k0 = math.ceil(self.t0 - eps)
        k1 = math.floor(self.t_end + eps)
        return np.arange(k0, k1 + 1, dtype=np.float64)

    def sample(self, rate_hz: float, dt_s: float = 0.1) -> np.ndarray:
        """Values on a uniform grid from t0 at ``rate_hz`` (samples per second), (M, D).

        ``dt_s`` is the length of one step in seconds. The grid includes t_end when it falls on it.
        """
        rate_hz = float(rate_hz)
        dt_s = float(dt_s)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: must be finite and > 0, got {rate_hz}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s: must be finite and > 0, got {dt_s}")
        h = 1.0 / (rate_hz * dt_s)  # grid spacing in steps
        n = int(math.floor(self.duration / h + 1e-9)) + 1
        return self.evaluate(self.t0 + h * np.arange(n))

    # ------------------------------------------------------------ construction
    @classmethod
    def from_keypoints(cls, t0: float, keypoints, kind: str = "linear") -> "Trajectory":
        """Trajectory through ``keypoints`` (K, D) at steps t0, t0+1, ..., t0+K-1.

        ``kind="linear"``: piecewise linear (the refiner bypass). ``kind="cubic"``: natural cubic
        spline (zero second derivative at both ends). Needs K >= 2.
        """
        kp = _as_float_array(keypoints, "keypoints", 2)
        if kp.shape[0] < 2:
            raise ValueError(f"keypoints: need at least 2 keypoints, got {kp.shape[0]}")
        if kp.shape[1] < 1:
            raise ValueError("keypoints: dimension axis is empty")
        n = kp.shape[0] - 1
        durations = np.ones(n)
        coeffs = np.zeros((n, kp.shape[1], N_COEFFS))
        if kind == "linear":
            coeffs[:, :, 0] = kp[:-1]
            coeffs[:, :, 1] = kp[1:] - kp[:-1]
        elif kind == "cubic":
            m = _natural_cubic_second_derivatives(kp)
            # Unit spacing: S_i(τ) = y_i + b τ + (m_i/2) τ² + (m_{i+1}-m_i)/6 τ³.
            coeffs[:, :, 0] = kp[:-1]
            coeffs[:, :, 1] = (kp[1:] - kp[:-1]) - (2.0 * m[:-1] + m[1:]) / 6.0
            coeffs[:, :, 2] = m[:-1] / 2.0
            coeffs[:, :, 3] = (m[1:] - m[:-1]) / 6.0
        else:
            raise ValueError(f"kind: must be 'linear' or 'cubic', got {kind!r}")
        return cls(t0=t0, durations=durations, coeffs=coeffs)

    def joined(self, t: float, pva, blend: float) -> "Trajectory":
        """This trajectory from step time ``t`` on, joined C² to a plan whose state at ``t`` is
        ``pva`` (3, D: value, velocity, acceleration in step time): the difference is added
        and faded out with a quintic over ``blend`` steps (less where the trajectory ends
        sooner), after which this trajectory is unchanged. ``t`` must lie in [t0, t_end)."""
        t = float(t)
        if not (self.t0 - 1e-9 <= t < self.t_end):
            raise ValueError(f"t: must lie in [t0, t_end) = [{self.t0}, {self.t_end}), got {t}")
        pva = _as_float_array(pva, "pva", 2)
        if pva.shape != (3, self.dim):
            raise ValueError(f"pva: expected shape (3, {self.dim}), got {pva.shape}")
        rel = max(t - self.t0, 0.0)
        span = min(float(blend), self._knots[-1] - rel)
        if not (math.isfinite(span) and span > 0):
            raise ValueError(f"blend: must be finite and > 0, got {blend}")
        # cut points (relative to t0): the join, the end of the blend, and the original knots
        cuts = np.unique(np.r_[rel, rel + span, self._knots[(self._knots > rel) & (self._knots < self._knots[-1])]])
        cuts = np.r_[cuts[cuts >= rel], self._knots[-1]]
        cuts = np.unique(cuts)
        starts, ends = cuts[:-1], cuts[1:]
        idx = np.clip(np.searchsorted(self._knots, starts, side="right") - 1, 0, self.n_pieces - 1)
        coeffs = np.stack([_shift(self.coeffs[i], a - self._knots[i]) for i, a in zip(idx, starts)])
        # the quintic that takes the state difference at the join to zero at rel + span
        d = pva - self.evaluate_pva(t)
        b = np.zeros((self.dim, N_COEFFS))
        b[:, 0], b[:, 1], b[:, 2] = d[0], d[1], d[2] / 2.0
        T = span
        m = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
        rhs = -np.stack([b[:, 0] + b[:, 1] * T + b[:, 2] * T**2, b[:, 1] + 2 * b[:, 2] * T, 2 * b[:, 2]])
        b[:, 3:] = np.linalg.solve(m, rhs).T
        for j, a in enumerate(starts):
            if a < rel + span - 1e-12:
                coeffs[j] += _shift(b, a - rel)
        return Trajectory(t0=self.t0 + rel, durations=ends - starts, coeffs=coeffs)

    # ------------------------------------------------------------ serialization
    def to_dict(self) -> dict:
        """Plain-numpy dict for the message codec: ``t0`` (float), ``durations``, ``coeffs``."""
        return {
            "t0": float(self.t0),
            "durations": np.array(self.durations, dtype=np.float64),
            "coeffs": np.array(self.coeffs, dtype=np.float64),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Trajectory":
        if not isinstance(d, dict):
            raise ValueError(f"d: expected a dict, got {type(d).__name__}")
        for key in ("t0", "durations", "coeffs"):
            if key not in d:
                raise ValueError(f"{key}: missing from trajectory dict")
        return cls(t0=d["t0"], durations=d["durations"], coeffs=d["coeffs"])

    def __eq__(self, other) -> bool:  # arrays make the generated __eq__ ambiguous
        if not isinstance(other, Trajectory):
            return NotImplemented
        return (
            self.t0 == other.t0
            and self.durations.shape == other.durations.shape
            and self.coeffs.shape == other.coeffs.shape
            and bool(np.array_equal(self.durations, other.durations))
            and bool(np.array_equal(self.coeffs, other.coeffs))
        )

    __hash__ = None  # mutable-free but array-valued: not hashable


def plan_pva(step: int, traj: "Trajectory | None", value_at: Callable[[int], np.ndarray | None]) -> np.ndarray | None:
    """(3, D) value, velocity and acceleration in step time of a committed plan at ``step``.

    From ``traj`` when it covers ``step``, else by backward differences of the committed values
    (``value_at(k)``: the action committed for step k, or None); None when nothing is committed
    at ``step``. The executor (announcing a request's start) and ``ExecState`` (a service's view
    of the plan) both use this rule, so a chunk starts where the executor will be.
    """
    if traj is not None and traj.t0 - 1e-9 <= step <= traj.t_end + 1e-9:
        return traj.evaluate_pva(float(step))
    c0 = value_at(step)
    if c0 is None:
        return None
    c0 = np.asarray(c0, dtype=np.float64)
    pva = np.zeros((3, c0.shape[0]))
    pva[0] = c0
    c1 = value_at(step - 1)
    if c1 is not None:
        pva[1] = c0 - c1
        c2 = value_at(step - 2)
        if c2 is not None:
            pva[2] = c0 - 2 * np.asarray(c1, dtype=np.float64) + c2
    return pva


def command_pva(base: np.ndarray, pos, vel, acc, dt: float) -> np.ndarray:
    """(3, D) start state at a commanded (or measured) end effector: ``base`` for every dim,
    its position replaced by ``pos``, velocity (m/s) and acceleration (m/s²) converted to step
    time with the step period ``dt``."""
    pva = np.zeros((3, len(base)))
    pva[0] = base
    pva[0, :3] = pos
    pva[1, :3] = np.asarray(vel, dtype=np.float64) * dt
    pva[2, :3] = np.asarray(acc, dtype=np.float64) * dt * dt
    return pva


def _natural_cubic_second_derivatives(y: np.ndarray) -> np.ndarray:
    """Second derivatives of the natural cubic spline through y (K, D) at unit spacing."""
    k = y.shape[0]
    m = np.zeros_like(y)
    if k < 3:
        return m
    # Tridiagonal system (1, 4, 1) m_{1..K-2} = 6 (y_{i+1} - 2 y_i + y_{i-1}), Thomas algorithm.
    rhs = 6.0 * (y[2:] - 2.0 * y[1:-1] + y[:-2])
    n = k - 2
    cp = np.zeros(n)
    dp = np.zeros_like(rhs)
    cp[0] = 1.0 / 4.0
    dp[0] = rhs[0] / 4.0
    for i in range(1, n):
        denom = 4.0 - cp[i - 1]
        cp[i] = 1.0 / denom
        dp[i] = (rhs[i] - dp[i - 1]) / denom
    m_inner = np.zeros_like(rhs)
    m_inner[-1] = dp[-1]
    for i in range(n - 2, -1, -1):
        m_inner[i] = dp[i] - cp[i] * m_inner[i + 1]
    m[1:-1] = m_inner
    return m
