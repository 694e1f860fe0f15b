"""MINCO, s = 3: minimum-jerk quintic splines through waypoints, with adjoint gradients.

Units: everything here is in **step time** (1.0 = one action period Δt). Coefficients are per
piece, ascending powers of local time τ ∈ [0, T_i]; derivatives are w.r.t. step time. To convert
the jerk energy to SI, divide by Δt**5 (jerk scales with Δt**-3, and dt = Δt dτ).

For N pieces with durations T (N,), the unknowns are the 6N coefficient rows (piece i owns rows
6i..6i+5, powers 0..5) shared by every dimension, so one banded factorization of M(T) serves all
D right-hand sides. Row layout of M c = b (GCOPTER's order):

- rows 0, 1, 2: head position, velocity, acceleration (c0 = p, c1 = v, 2 c2 = a);
- for each junction i = 0..N-2, rows 6i+3..6i+8: jerk and snap continuity, waypoint q_i,
  then position, velocity and acceleration continuity;
- rows 6N-3..6N-1: the tail. ``tail="fixed"``: end position, velocity, acceleration given.
  ``tail="free"``: end position given, end velocity and acceleration free; the optimality
  (natural) conditions of minimum jerk are then jerk(T) = 0 and snap(T) = 0.

Lower and upper bandwidths are both 6; LAPACK's banded LU (dgbtrf, partial pivoting) factorizes
once per solve and dgbtrs solves both M c = b and the adjoint Mᵀ G = ∂K/∂c.

Adjoint (GCOPTER's ``propogateGrad``): for any cost K(c, T), with Mᵀ G = ∂K/∂c,
dK/dq_i = G[waypoint row of q_i], and dK/dT_i = ∂K/∂T_i − Σ_r G[r]·((∂M/∂T_i) c)[r] over the rows
r that hold T_i, where each such row's (∂M/∂T_i) c is the next derivative of its condition at the
end of piece i (snap, crackle, velocity, velocity, acceleration, jerk for a junction block).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.linalg.lapack import dgbtrf, dgbtrs

__all__ = ["MincoS3", "SingularSystemError", "energy", "energy_grad", "energy_and_grad", "TAIL_MODES"]


class SingularSystemError(ValueError):
    """M(T) could not be factorized (a zero pivot), e.g. for durations spanning many orders of
    magnitude. A ValueError, so callers that validate durations keep working; the optimizer
    catches this class alone and treats the trial point as infeasible."""


TAIL_MODES = ("free", "fixed")
_KL = 6
_KU = 6
_LDAB = 2 * _KL + _KU + 1


def energy(coeffs: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Jerk energy ∫‖p‴‖² per dimension, summed over pieces: (D,).

    ``coeffs`` (N, 6, D) ascending powers, ``durations`` (N,).
    """
    c3, c4, c5 = coeffs[:, 3], coeffs[:, 4], coeffs[:, 5]
    t1 = durations[:, None]
    t2 = t1 * t1
    t3 = t2 * t1
    e = (
        36.0 * c3 * c3 * t1
        + 144.0 * c3 * c4 * t2
        + 192.0 * c4 * c4 * t3
        + 240.0 * c3 * c5 * t3
        + 720.0 * c4 * c5 * t2 * t2
        + 720.0 * c5 * c5 * t3 * t2
    )
    return e.sum(axis=0)


def energy_grad(coeffs: np.ndarray, durations: np.ndarray, weights: np.ndarray | None = None):
    """Partial derivatives of Σ_d w_d E_d w.r.t. coeffs (N, 6, D) and durations (N,).

    ``weights`` (D,) defaults to ones. ∂E/∂T_i is the squared jerk at the end of piece i.
    """
    c3, c4, c5 = coeffs[:, 3], coeffs[:, 4], coeffs[:, 5]
    t1 = durations[:, None]
    t2 = t1 * t1
    t3 = t2 * t1
    t4 = t2 * t2
    t5 = t4 * t1
    gc = np.zeros_like(coeffs)
    gc[:, 3] = 72.0 * c3 * t1 + 144.0 * c4 * t2 + 240.0 * c5 * t3
    gc[:, 4] = 144.0 * c3 * t2 + 384.0 * c4 * t3 + 720.0 * c5 * t4
    gc[:, 5] = 240.0 * c3 * t3 + 720.0 * c4 * t4 + 1440.0 * c5 * t5
    jerk_end = 6.0 * c3 + 24.0 * c4 * t1 + 60.0 * c5 * t2
    if weights is None:
        gt = np.sum(jerk_end * jerk_end, axis=1)
    else:
        w = np.asarray(weights, dtype=np.float64)
        gc *= w
        gt = (jerk_end * jerk_end) @ w
    return gc, gt


# Jerk energy of one piece and one dim as a quadratic form in (c3, c4, c5):
# E = hᵀ Q(T) h with Q[a, b] = _EQ_COEF[a, b] * T**_EQ_POW[a, b]; ∂E/∂T = hᵀ Q'(T) h (jerk² at T).
_EQ_COEF = np.array([[36.0, 72.0, 120.0], [72.0, 192.0, 360.0], [120.0, 360.0, 720.0]])
_EQ_POW = np.array([[1, 2, 3], [2, 3, 4], [3, 4, 5]])
_EQD_COEF = _EQ_COEF * _EQ_POW
_EQD_POW = _EQ_POW - 1
_EQ2_COEF = np.concatenate([_EQ_COEF, _EQD_COEF])
_EQ2_POW = np.concatenate([_EQ_POW, _EQD_POW])


def energy_and_grad(coeffs: np.ndarray, durations: np.ndarray, weights: np.ndarray, per_piece: bool = False):
    """Σ_d w_d E_d and its partials w.r.t. coeffs (N, 6, D) and durations (N,), in one pass.

    With ``per_piece`` the energy is returned per piece, (N,), instead of as a float.
    """
    t = durations
    pw = np.empty((t.shape[0], 6))
    pw[:, 0] = 1.0
    pw[:, 1:] = t[:, None]
    np.cumprod(pw, axis=1, out=pw)
    q2 = _EQ2_COEF * pw[:, _EQ2_POW]  # (N, 6, 3): rows 0..2 = Q, rows 3..5 = Q'
    h = coeffs[:, 3:6]  # (N, 3, D)
    qh2 = q2 @ (h * weights)  # (N, 6, D)
    qh = qh2[:, :3]  # ½ ∂E/∂h
    hq = h * qh
    e = hq.sum(axis=(1, 2)) if per_piece else float(hq.sum())
    gc = np.zeros_like(coeffs)
    gc[:, 3:6] = 2.0 * qh
    gt = (h * qh2[:, 3:]).sum(axis=(1, 2))
    return e, gc, gt


class MincoS3:
    """The MINCO s = 3 map (head, waypoints, tail, T) -> quintic coefficients.

    Construct once per problem size; call :meth:`solve` for each duration vector (it keeps the
    factorization for :meth:`propagate_grad`).

    Parameters
    ----------
    n_pieces : number of pieces N (>= 1).
    dim : number of dimensions D.
    tail : ``"free"`` (natural end conditions) or ``"fixed"`` (end v, a given).
    """

    def __init__(self, n_pieces: int, dim: int, tail: str = "free") -> None:
        if int(n_pieces) < 1:
            raise ValueError(f"n_pieces: must be >= 1, got {n_pieces}")
        if int(dim) < 1:
            raise ValueError(f"dim: must be >= 1, got {dim}")
        if tail not in TAIL_MODES:
            raise ValueError(f"tail: must be one of {TAIL_MODES}, got {tail!r}")
        self.n = int(n_pieces)
        self.dim = int(dim)
        self.tail = tail
        n = self.n
        self._size = 6 * n
        (
            self._junction_dorders,
            self._tail_dorders,
            self._q_rows,
            self._ab_template,
            self._b_rows,
            self._b_cols,
            self._b_src,
            self._adj_src,
            self._adj_piece,
        ) = _pattern(n, tail)
        self._lu = None
        self._piv = None
        self.coeffs = None  # (N, 6, D) after solve
        self.durations = None

    @staticmethod
    def _deriv_basis(t: np.ndarray) -> np.ndarray:
        """(N, 6, 6): d^r/dτ^r τ^k at τ = t for derivative order r = 0..5 and power k = 0..5."""
        pw = np.empty((t.shape[0], 7))  # powers 0..5 then a zero column for vanishing terms
        pw[:, 0] = 1.0
        pw[:, 1:6] = t[:, None]
        np.cumprod(pw[:, :6], axis=1, out=pw[:, :6])
        pw[:, 6] = 0.0
        return pw[:, _SHIFT6] * _FALL6

    def _fill(self, basis: np.ndarray) -> np.ndarray:
        ab = self._ab_template.copy()
        ab[self._b_rows, self._b_cols] = basis.reshape(-1)[self._b_src]  # every sign is +1
        return ab

    # ----------------------------------------------------------------- solve
    def solve(
        self, head: np.ndarray, waypoints: np.ndarray, durations: np.ndarray, tail_va: np.ndarray | None = None
    ) -> np.ndarray:
        """Coefficients (N, 6, D) of the minimum-jerk spline.

        head : (3, D) start position, velocity, acceleration.
        waypoints : (N, D): q_0..q_{N-2} at the interior junctions, then the end position.
        durations : (N,) > 0.
        tail_va : (2, D) end velocity and acceleration for ``tail="fixed"`` (default zeros);
            ignored for ``tail="free"``.
        """
        n = self.n
        durations = np.asarray(durations, dtype=np.float64)
        if durations.shape != (n,):
            raise ValueError(f"durations: expected shape ({n},), got {durations.shape}")
        if not np.all(np.isfinite(durations)) or np.any(durations <= 0):
            raise ValueError("durations: must be finite and > 0")
        return self.solve_rhs(durations, self.rhs(head, waypoints, tail_va))

    def rhs(self, head: np.ndarray, waypoints: np.ndarray, tail_va: np.ndarray | None = None):
        """Right-hand side b (6N, D) of M c = b; arguments as in :meth:`solve` (shapes checked)."""
        n, d = self.n, self.dim
        head = np.asarray(head, dtype=np.float64)
        waypoints = np.asarray(waypoints, dtype=np.float64)
        if head.shape != (3, d):
            raise ValueError(f"head: expected shape (3, {d}), got {head.shape}")
        if waypoints.shape != (n, d):
            raise ValueError(f"waypoints: expected shape ({n}, {d}), got {waypoints.shape}")
        b = np.zeros((self._size, d))
        b[0:3] = head
        b[self._q_rows] = waypoints
        if self.tail == "fixed" and tail_va is not None:
            tail_va = np.asarray(tail_va, dtype=np.float64)
            if tail_va.shape != (2, d):
                raise ValueError(f"tail_va: expected shape (2, {d}), got {tail_va.shape}")
            b[6 * n - 2 : 6 * n] = tail_va
        return b

    def solve_rhs(self, durations: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Coefficients (N, 6, D) for a prepared right-hand side (see :meth:`rhs`); no checks on b.

        The hot path of the optimizer: durations must be a finite, positive (N,) float array.
        """
        basis = self._deriv_basis(durations)
        lu, piv, info = dgbtrf(self._fill(basis), _KL, _KU, overwrite_ab=1)
        if info != 0:
            raise SingularSystemError(f"durations: MINCO system is singular (LAPACK info {info})")
        c, info = dgbtrs(lu, _KL, _KU, b, piv, trans=0)
        self._lu, self._piv = lu, piv
        self._basis = basis
        self.durations = durations
        self.coeffs = c.reshape(self.n, 6, self.dim)
        return self.coeffs

    # --------------------------------------------------------------- adjoint
    def propagate_grad(self, grad_c: np.ndarray, grad_t: np.ndarray):
        """Total gradient of a cost K(c(q, T), T) w.r.t. waypoints, durations and head.

        grad_c : (N, 6, D) ∂K/∂c at the last :meth:`solve`; grad_t : (N,) ∂K/∂T (explicit part).
        Returns (grad_q (N, D), grad_T (N,), grad_head (3, D)).
        """
        if self._lu is None:
            raise ValueError("propagate_grad: call solve() first")
        n, d = self.n, self.dim
        gc = np.asarray(grad_c, dtype=np.float64).reshape(self._size, d)
        G, info = dgbtrs(self._lu, _KL, _KU, gc, self._piv, trans=1)
        grad_q = G[self._q_rows]
        grad_head = G[0:3].copy()
        ends = (self._basis @ self.coeffs).reshape(n * 6, d)  # derivatives at piece ends
        contrib = (G[3:] * ends[self._adj_src]).sum(axis=1)
        grad_t_total = np.asarray(grad_t, dtype=np.float64) - np.bincount(self._adj_piece, weights=contrib, minlength=n)
        return grad_q, grad_t_total, grad_head


@functools.lru_cache(maxsize=64)
def _pattern(n: int, tail: str):
    """Index tables of M for (N, tail), cached so repeated problems of one size skip the loops.

    A nonzero of M is either a constant (``dorder`` = -1) or entry ``dorder`` = 6·order + power
    of the derivative basis of piece ``piece`` at its end time T_piece.
    """
    rows, cols, const, dorder, piece = [], [], [], [], []

    def add_const(r, c, v):
        rows.append(r)
        cols.append(c)
        const.append(v)
        dorder.append(-1)
        piece.append(0)

    def add_basis(r, i, order):
        # row r gets d^order/dτ^order β(τ) at τ = T_i over piece i's 6 columns
        for k in range(order, 6):  # lower powers vanish after differentiation
            rows.append(r)
            cols.append(6 * i + k)
            const.append(0.0)
            dorder.append(order * 6 + k)
            piece.append(i)

    add_const(0, 0, 1.0)
    add_const(1, 1, 1.0)
    add_const(2, 2, 2.0)
    for i in range(n - 1):
        r0 = 6 * i + 3
        nxt = 6 * (i + 1)
        add_basis(r0 + 0, i, 3)
        add_const(r0 + 0, nxt + 3, -6.0)
        add_basis(r0 + 1, i, 4)
        add_const(r0 + 1, nxt + 4, -24.0)
        add_basis(r0 + 2, i, 0)
        add_basis(r0 + 3, i, 0)
        add_const(r0 + 3, nxt + 0, -1.0)
        add_basis(r0 + 4, i, 1)
        add_const(r0 + 4, nxt + 1, -1.0)
        add_basis(r0 + 5, i, 2)
        add_const(r0 + 5, nxt + 2, -2.0)
    r0 = 6 * n - 3
    if tail == "fixed":
        tail_orders = (0, 1, 2)
    else:
        tail_orders = (0, 3, 4)
    for j, order in enumerate(tail_orders):
        add_basis(r0 + j, n - 1, order)
    rows = np.array(rows)
    cols = np.array(cols)
    const = np.array(const)
    dorder = np.array(dorder)
    piece = np.array(piece)
    brow = _KL + _KU + rows - cols  # LAPACK band storage row
    # Orders of the rows that depend on T_i, for the adjoint: (∂M/∂T_i) c evaluated at T_i is
    # the next derivative of the row's condition. Interior junction rows 6i+3..6i+8 give
    # snap, crackle, vel, vel, acc, jerk; tail rows give (vel, acc, jerk) or (vel, snap, crackle).
    junction_dorders = np.array([4, 5, 1, 1, 2, 3])
    tail_dorders = np.array([1, 2, 3]) if tail == "fixed" else np.array([1, 4, 5])
    # Waypoint rows in b (interior waypoints then the end position).
    q_rows = np.concatenate([6 * np.arange(n - 1) + 5, [6 * n - 3]]).astype(int)
    is_basis = dorder >= 0
    # Band storage with the constant entries already in place; the T-dependent entries (all
    # with sign +1) are copied per solve from the flattened (N, 6, 6) derivative basis.
    ab_template = np.zeros((_LDAB, 6 * n))
    ab_template[brow[~is_basis], cols[~is_basis]] = const[~is_basis]
    b_rows = brow[is_basis]
    b_cols = cols[is_basis]
    b_src = piece[is_basis] * 36 + dorder[is_basis]
    # For the adjoint: rows 3..6N-1 of M depend on T of one piece each; the row's (∂M/∂T) c is
    # derivative ``order`` of that piece at its end.
    orders = np.concatenate([np.tile(junction_dorders, n - 1), tail_dorders])
    pieces = np.concatenate([np.repeat(np.arange(n - 1), 6), np.full(3, n - 1)])
    adj_src = pieces * 6 + orders  # index into the (N*6) rows of basis @ c
    out = (junction_dorders, tail_dorders, q_rows, ab_template, b_rows, b_cols, b_src, adj_src, pieces)
    for arr in out:
        arr.flags.writeable = False  # shared between instances through the cache
    return out


def _falling() -> np.ndarray:
    out = np.zeros((6, 6))
    for r in range(6):
        for k in range(r, 6):
            v = 1.0
            for j in range(r):
                v *= k - j
            out[r, k] = v
    return out


_FALL6 = _falling()
# _SHIFT6[r, k] = k - r where k >= r, else 6 (the zero column): power of τ left after r derivatives.
_SHIFT6 = np.array([[k - r if k >= r else 6 for k in range(6)] for r in range(6)])
