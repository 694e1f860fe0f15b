"""The paper's ``Local`` baseline: a local safety filter on the policy's action chunk.

Each action position is checked as a sphere of r_ee, and each segment between consecutive
positions (starting from the current end-effector position) as a swept sphere. Colliding actions
are projected to the nearest end-effector position with r_ee + s_m clearance (along the distance
gradient, i.e. onto the inflated obstacle surface), and each run of colliding actions is replaced
by a short A* detour on the inflated grid between the last free action before it and the next
free action after it, resampled by arc length to the same number of actions. Orientation and
gripper are left as the policy produced them. The result always has the chunk's length.

The scene's arm parts are offsets from the TCP measured in one pose of the arm. Given a
:class:`TurningHand`, the parts that turn with the hand are checked and projected at each
action's own orientation as well as in the measured pose (the segments and the detours' grid
keep the measured pose). Checking them at the action's orientation only, or refusing detours
that the grid could not check so, made contacts more frequent (reports/planner.md).

A :class:`StallGuard` ends a stall: where the filter has reshaped the policy's chunks for
several cycles in a row while the goal is blocked, the policy is pushing toward a point it
cannot reach, and each reshaped chunk runs along the obstacle's edge; the guard then holds the
hand (:func:`hold_chunk`) until the policy sends a chunk that needs no such reshaping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import rot6d_to_matrix
from services.planner.astar import SNAP_RADIUS, AStarParams, astar_world
from services.planner.collision import Scene, arm_spheres

__all__ = [
    "LocalFilterParams",
    "LocalFilterResult",
    "StallGuard",
    "TurningHand",
    "hold_chunk",
    "local_filter",
    "project_free",
]

_PROBES = np.concatenate([np.eye(3), -np.eye(3)])


@dataclass(frozen=True)
class LocalFilterParams:
    project_iters: int = 4
    project_extra: float = 0.005  # aim this far beyond r_ee + s_m so grid cells read free
    astar: AStarParams = AStarParams(max_expansions=4000, heuristic_weight=1.5)
    snap_radius: int = SNAP_RADIUS
    seg_step: float = 0.005  # sampling step of the segment checks (m)


@dataclass
class LocalFilterResult:
    chunk: np.ndarray  # (T, 10)
    changed: bool
    n_colliding: int  # actions found colliding before filtering
    collision_free: bool  # whether the filtered chunk passes the same check
    detours: int = 0  # runs replaced by an A* detour
    detour_failed: int = 0  # runs where A* failed (projection kept)


@dataclass(frozen=True)
class TurningHand:
    """The arm parts that turn with the hand, to be checked at each action's own orientation.

    Used with the filter's scene, which keeps every part in its measured pose (the hand turns on
    its way to an action's orientation, so the measured pose stays checked). ``spheres``:
    centres (K, 3) covering the turning parts, offsets from the TCP in world axes at the
    orientation ``R_s`` they were measured at, and ``pads`` (K,), each sphere's radius (plus the
    arm margin) beyond the hand sphere's, so that one signed distance serves both: an action
    collides below ``r_ee`` and is clear at ``r_ee + s_m``.
    """

    bare: Scene  # the scene's obstacles alone, for the turned spheres
    spheres: np.ndarray
    pads: np.ndarray
    R_s: np.ndarray

    @classmethod
    def build(cls, scene: Scene, arm, tcp_rot6d) -> "TurningHand | None":
        """For the filter's ``scene`` (built with ``arm``) and ``tcp_rot6d``; None where no part
        turns with the hand or the orientation is not given. Raises :class:`WorkCapExceeded`
        beyond the scene's caps."""
        turning = [p for p in arm or [] if getattr(p, "rigid", False)]
        if not turning or tcp_rot6d is None:
            return None
        prm = scene.params
        offs, rads = arm_spheres(turning, prm.r_ee, prm.max_arm_spheres, margin=prm.arm_margin)
        return cls(
            bare=Scene(scene.obstacles, prm, build_grid=False),
            spheres=offs,
            pads=rads + prm.arm_margin - prm.r_ee,
            R_s=rot6d_to_matrix(np.asarray(tcp_rot6d, dtype=np.float64)),
        )

    def distance(self, scene: Scene, P: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Signed distance (M,) of TCP positions ``P`` (M, 3) at orientations ``R`` (M, 3, 3),
        in the hand sphere's terms: the smallest of ``scene``'s (the hand and the parts as
        measured) and the turned parts'."""
        d = scene.signed_distance(P)
        if len(self.bare) == 0 or len(self.pads) == 0:
            return d
        turn = R @ self.R_s.T  # (M, 3, 3): from the measured orientation to each action's
        pts = P[:, None, :] + np.einsum("mij,kj->mki", turn, self.spheres)
        dt = self.bare.signed_distance(pts.reshape(-1, 3)).reshape(len(P), -1) - self.pads[None]
        return np.minimum(d, dt.min(axis=1))

    def distance_gradient(
        self, scene: Scene, P: np.ndarray, R: np.ndarray, eps: float = 1e-5
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`distance` and its unit gradient in the position (central differences)."""
        m = len(P)
        probe = (P[:, None, :] + eps * _PROBES[None]).reshape(-1, 3)
        dd = self.distance(scene, np.concatenate([P, probe]), np.concatenate([R, np.repeat(R, 6, axis=0)]))
        d0, dp = dd[:m], dd[m:].reshape(m, 6)
        g = (dp[:, :3] - dp[:, 3:]) / (2 * eps)
        g = np.where(np.isfinite(g), g, 0.0)
        n = np.linalg.norm(g, axis=1)
        return d0, np.where(n[:, None] > 1e-9, g / np.maximum(n, 1e-12)[:, None], 0.0)


@dataclass
class StallGuard:
    """Counts consecutive stalled cycles (a filter-reshaped chunk against a blocked goal) and
    says when to hold: from the ``chunks + 1``-th in a row (``chunks`` = 0: never). Any other
    cycle, and a new episode (:meth:`reset`), end the run."""

    chunks: int
    run: int = 0

    def step(self, stalled: bool) -> bool:
        self.run = self.run + 1 if stalled else 0
        return self.chunks > 0 and self.run > self.chunks

    def reset(self) -> None:
        self.run = 0


def hold_chunk(chunk: np.ndarray, p: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
    """The chunk (T, 10) held at position ``p`` (3,), with the orientation and gripper of
    ``pose`` (10,: the command where the chunk takes effect) throughout, or of the chunk's first
    action without one: a stop where the hand is. The policy's own orientation and gripper
    would turn the palm or open the fingers toward the obstacle it is stalled against."""
    C = np.asarray(chunk, dtype=np.float64)
    src = C[0] if pose is None else np.asarray(pose, dtype=np.float64).reshape(-1)
    if src.shape != (C.shape[1],) or not np.all(np.isfinite(src)):
        src = C[0]
    out = np.repeat(src[None], C.shape[0], axis=0)
    out[:, :3] = np.asarray(p, dtype=np.float64).reshape(3)
    return out


def _project(dist_grad, P: np.ndarray, clearance: float, iters: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    P = P.copy()
    for _ in range(iters):
        d, g = dist_grad(P)
        bad = d < clearance
        if not bad.any():
            break
        P[bad] += (clearance - d[bad])[:, None] * g[bad]
        P = np.clip(P, lo, hi)
    return P


def project_free(scene: Scene, points: np.ndarray, clearance: float, iters: int = 4) -> np.ndarray:
    """Move points with signed distance below ``clearance`` along the distance gradient until
    they reach it (exact in one step for a single convex obstacle; iterated for several)."""
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    return _project(scene.distance_gradient, P, clearance, iters, scene.lo, scene.hi)


def _colliding(
    scene: Scene, p_ee: np.ndarray, P: np.ndarray, step: float, hand: TurningHand | None = None, R=None
) -> np.ndarray:
    """Per action: its sphere or the segment reaching it touches an obstacle (r_ee). With a
    ``hand``, the turning parts count at each action's orientation ``R`` too."""
    r = scene.params.r_ee
    if len(scene) == 0:
        return np.zeros(P.shape[0], dtype=bool)
    seg = scene.polyline_clearance(np.vstack([p_ee, P]), step)  # segment k ends at action k
    d = scene.signed_distance(P) if hand is None else hand.distance(scene, P, R)
    return (d < r) | (seg < r)


def _resample(path: np.ndarray, n: int) -> np.ndarray:
    """n points strictly inside a polyline, evenly spaced by arc length."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 1e-12:
        return np.repeat(path[:1], n, axis=0)
    q = s[-1] * (np.arange(1, n + 1) / (n + 1))
    return np.stack([np.interp(q, s, path[:, k]) for k in range(3)], axis=1)


def local_filter(
    chunk: np.ndarray,
    p_ee: np.ndarray,
    scene: Scene,
    params: LocalFilterParams | None = None,
    hand: TurningHand | None = None,
) -> LocalFilterResult:
    """Filter a policy chunk (T, 10) given the current end-effector position (3,); ``hand``:
    check the parts that turn with the hand at each action's orientation (module doc).

    Raises :class:`~services.planner.collision.WorkCapExceeded` when the segment checks would
    sample more than the scene's ``max_check_samples`` (a chunk or position far outside the
    workspace); the A* detours are bounded by ``params.astar``.
    """
    prm = params or LocalFilterParams()
    C = np.asarray(chunk, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != 10 or C.shape[0] < 1 or not np.all(np.isfinite(C)):
        raise ValueError(f"chunk must be a finite (T, 10) array, got shape {C.shape}")
    p0 = np.asarray(p_ee, dtype=np.float64).reshape(-1)
    if p0.shape != (3,) or not np.all(np.isfinite(p0)):
        raise ValueError(f"p_ee must be 3 finite numbers, got {p_ee!r}")
    P = C[:, :3].copy()
    R = rot6d_to_matrix(C[:, 3:9]) if hand is not None else None
    bad = _colliding(scene, p0, P, prm.seg_step, hand, R)
    n_bad = int(bad.sum())
    if n_bad == 0:
        return LocalFilterResult(C.copy(), False, 0, True)
    if scene.grid is None:
        raise ValueError("scene must be built with build_grid=True for the local filter")
    target = scene.params.clearance + prm.project_extra
    if hand is None:
        P[bad] = project_free(scene, P[bad], target, prm.project_iters)
    else:
        Rb = R[bad]
        P[bad] = _project(
            lambda Q: hand.distance_gradient(scene, Q, Rb), P[bad], target, prm.project_iters, scene.lo, scene.hi
        )
    detours = failed = 0
    T = P.shape[0]
    k = 0
    while k < T:
        if not bad[k]:
            k += 1
            continue
        j = k
        while j + 1 < T and bad[j + 1]:
            j += 1
        a = P[k - 1] if k > 0 else p0  # last free state before the run
        b = P[j + 1] if j + 1 < T else P[j]  # next free action (or the projected last one)
        n_inner = (j - k + 1) if j + 1 < T else (j - k)
        res = astar_world(scene.grid, a, b, prm.astar, snap_radius=prm.snap_radius)
        if res.ok and n_inner > 0:
            path = np.vstack([a, res.path, b])
            P[k : k + n_inner] = _resample(path, n_inner)
            detours += 1
        elif not res.ok:
            failed += 1
        k = j + 1
    out = C.copy()
    out[:, :3] = P
    still = _colliding(scene, p0, P, prm.seg_step, hand, R)
    return LocalFilterResult(out, True, n_bad, not bool(still.any()), detours, failed)
