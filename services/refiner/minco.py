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
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dgbtrf, dgbtrs

__all__ = ["MincoS3", "energy", "energy_grad", "TAIL_MODES"]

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
        self._build_pattern()
        self._lu = None
        self._piv = None
        self.coeffs = None  # (N, 6, D) after solve
        self.durations = None

    # ------------------------------------------------------------------ band
    def _build_pattern(self) -> None:
        """Index pattern of M: (row, col, kind, piece) for every nonzero, fixed for (N, tail).

        ``kind`` selects the value: a constant, or a power/derivative coefficient of T_piece.
        Values are filled in :meth:`_fill` from a (N, 4, 6) table of derivative bases at T.
        """
        n = self.n
        rows, cols, const, dorder, piece, sign = [], [], [], [], [], []

        def add_const(r, c, v):
            rows.append(r); cols.append(c); const.append(v); dorder.append(-1); piece.append(0); sign.append(1.0)

        def add_basis(r, i, order, s=1.0):
            # row r gets s * d^order/dτ^order β(τ) at τ = T_i over piece i's 6 columns
            for k in range(order, 6):  # lower powers vanish after differentiation
                rows.append(r); cols.append(6 * i + k); const.append(0.0)
                dorder.append(order * 6 + k); piece.append(i); sign.append(s)

        add_const(0, 0, 1.0)
        add_const(1, 1, 1.0)
        add_const(2, 2, 2.0)
        for i in range(n - 1):
            r0 = 6 * i + 3
            nxt = 6 * (i + 1)
            add_basis(r0 + 0, i, 3); add_const(r0 + 0, nxt + 3, -6.0)
            add_basis(r0 + 1, i, 4); add_const(r0 + 1, nxt + 4, -24.0)
            add_basis(r0 + 2, i, 0)
            add_basis(r0 + 3, i, 0); add_const(r0 + 3, nxt + 0, -1.0)
            add_basis(r0 + 4, i, 1); add_const(r0 + 4, nxt + 1, -1.0)
            add_basis(r0 + 5, i, 2); add_const(r0 + 5, nxt + 2, -2.0)
        r0 = 6 * n - 3
        if self.tail == "fixed":
            tail_orders = (0, 1, 2)
        else:
            tail_orders = (0, 3, 4)
        for j, order in enumerate(tail_orders):
            add_basis(r0 + j, n - 1, order)
        self._rows = np.array(rows)
        self._cols = np.array(cols)
        self._const = np.array(const)
        self._dorder = np.array(dorder)
        self._piece = np.array(piece)
        self._sign = np.array(sign)
        self._is_basis = self._dorder >= 0
        self._brow = _KL + _KU + self._rows - self._cols  # LAPACK band storage row
        # Orders of the rows that depend on T_i, for the adjoint: (∂M/∂T_i) c evaluated at T_i is
        # the next derivative of the row's condition. Interior junction rows 6i+3..6i+8 give
        # snap, crackle, vel, vel, acc, jerk; tail rows give (vel, acc, jerk) or (vel, snap, crackle).
        self._junction_dorders = np.array([4, 5, 1, 1, 2, 3])
        self._tail_dorders = np.array([1, 2, 3]) if self.tail == "fixed" else np.array([1, 4, 5])
        # Waypoint rows in b (interior waypoints then the end position).
        self._q_rows = np.concatenate([6 * np.arange(n - 1) + 5, [6 * n - 3]]).astype(int)

    @staticmethod
    def _deriv_basis(t: np.ndarray, max_order: int = 5) -> np.ndarray:
        """(N, max_order+1, 6): d^r/dτ^r τ^k at τ = t for r = 0..max_order, k = 0..5."""
        n = t.shape[0]
        pw = np.ones((n, 6))
        for k in range(1, 6):
            pw[:, k] = pw[:, k - 1] * t
        out = np.zeros((n, max_order + 1, 6))
        for r in range(max_order + 1):
            fall = _FALL6[r]
            out[:, r, r:] = fall[r:] * pw[:, : 6 - r]
        return out

    def _fill(self, basis: np.ndarray) -> np.ndarray:
        ab = np.zeros((_LDAB, self._size))
        vals = self._const.copy()
        m = self._is_basis
        flat = basis[:, :5, :].reshape(self.n, 30)  # orders 0..4 used in M
        vals[m] = self._sign[m] * flat[self._piece[m], self._dorder[m]]
        ab[self._brow, self._cols] = vals
        return ab

    # ----------------------------------------------------------------- solve
    def solve(self, head: np.ndarray, waypoints: np.ndarray, durations: np.ndarray,
              tail_va: np.ndarray | None = None) -> np.ndarray:
        """Coefficients (N, 6, D) of the minimum-jerk spline.

        head : (3, D) start position, velocity, acceleration.
        waypoints : (N, D): q_0..q_{N-2} at the interior junctions, then the end position.
        durations : (N,) > 0.
        tail_va : (2, D) end velocity and acceleration for ``tail="fixed"`` (default zeros);
            ignored for ``tail="free"``.
        """
        n, d = self.n, self.dim
        durations = np.asarray(durations, dtype=np.float64)
        if durations.shape != (n,):
            raise ValueError(f"durations: expected shape ({n},), got {durations.shape}")
        if not np.all(np.isfinite(durations)) or np.any(durations <= 0):
            raise ValueError("durations: must be finite and > 0")
        head = np.asarray(head, dtype=np.float64)
        waypoints = np.asarray(waypoints, dtype=np.float64)
        if head.shape != (3, d):
            raise ValueError(f"head: expected shape (3, {d}), got {head.shape}")
        if waypoints.shape != (n, d):
            raise ValueError(f"waypoints: expected shape ({n}, {d}), got {waypoints.shape}")
        basis = self._deriv_basis(durations)
        lu, piv, info = dgbtrf(self._fill(basis), _KL, _KU, overwrite_ab=1)
        if info != 0:
            raise ValueError(f"durations: MINCO system is singular (LAPACK info {info})")
        b = np.zeros((self._size, d))
        b[0:3] = head
        b[self._q_rows] = waypoints
        if self.tail == "fixed" and tail_va is not None:
            tail_va = np.asarray(tail_va, dtype=np.float64)
            if tail_va.shape != (2, d):
                raise ValueError(f"tail_va: expected shape (2, {d}), got {tail_va.shape}")
            b[6 * n - 2: 6 * n] = tail_va
        c, info = dgbtrs(lu, _KL, _KU, b, piv, trans=0, overwrite_b=1)
        self._lu, self._piv = lu, piv
        self._basis = basis
        self.durations = durations
        self.coeffs = c.reshape(n, 6, d)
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
        c = self.coeffs  # (N, 6, D)
        basis = self._basis  # (N, 6, 6)
        # Derivatives of every piece at its end for the needed orders: (N, 6 orders, D)
        ends = np.einsum("nrk,nkd->nrd", basis, c)
        grad_t_total = np.array(grad_t, dtype=np.float64, copy=True)
        if n > 1:
            # Rows 6i+3..6i+8 for i < N-1 depend on T_i.
            gj = G[3: 6 * n - 3].reshape(n - 1, 6, d)
            dm = ends[: n - 1][:, self._junction_dorders, :]  # (N-1, 6, D)
            grad_t_total[: n - 1] -= np.einsum("nrd,nrd->n", gj, dm)
        gt_rows = G[6 * n - 3:]
        dm_tail = ends[n - 1][self._tail_dorders]
        grad_t_total[n - 1] -= np.sum(gt_rows * dm_tail)
        return grad_q, grad_t_total, grad_head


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
