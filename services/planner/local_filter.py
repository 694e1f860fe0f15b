"""The paper's ``Local`` baseline: a local safety filter on the policy's action chunk.

Each action position is checked as a sphere of r_ee, and each segment between consecutive
positions (starting from the current end-effector position) as a swept sphere. Colliding actions
are projected to the nearest end-effector position with r_ee + s_m clearance (along the distance
gradient, i.e. onto the inflated obstacle surface), and each run of colliding actions is replaced
by a short A* detour on the inflated grid between the last free action before it and the next
free action after it, resampled by arc length to the same number of actions. Orientation and
gripper are left as the policy produced them. The result always has the chunk's length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.planner.astar import SNAP_RADIUS, AStarParams, astar_world
from services.planner.collision import Scene

__all__ = ["LocalFilterParams", "LocalFilterResult", "local_filter", "project_free"]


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


def project_free(scene: Scene, points: np.ndarray, clearance: float, iters: int = 4) -> np.ndarray:
    """Move points with signed distance below ``clearance`` along the distance gradient until
    they reach it (exact in one step for a single convex obstacle; iterated for several)."""
    P = np.atleast_2d(np.asarray(points, dtype=np.float64)).copy()
    for _ in range(iters):
        d, g = scene.distance_gradient(P)
        bad = d < clearance
        if not bad.any():
            break
        P[bad] += (clearance - d[bad])[:, None] * g[bad]
        P = np.clip(P, scene.lo, scene.hi)
    return P


def _colliding(scene: Scene, p_ee: np.ndarray, P: np.ndarray, step: float) -> np.ndarray:
    """Per action: its sphere or the segment reaching it touches an obstacle (r_ee)."""
    r = scene.params.r_ee
    if len(scene) == 0:
        return np.zeros(P.shape[0], dtype=bool)
    seg = scene.polyline_clearance(np.vstack([p_ee, P]), step)  # segment k ends at action k
    return (scene.signed_distance(P) < r) | (seg < r)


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
) -> LocalFilterResult:
    """Filter a policy chunk (T, 10) given the current end-effector position (3,).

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
    bad = _colliding(scene, p0, P, prm.seg_step)
    n_bad = int(bad.sum())
    if n_bad == 0:
        return LocalFilterResult(C.copy(), False, 0, True)
    if scene.grid is None:
        raise ValueError("scene must be built with build_grid=True for the local filter")
    target = scene.params.clearance + prm.project_extra
    P[bad] = project_free(scene, P[bad], target, prm.project_iters)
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
    still = _colliding(scene, p0, P, prm.seg_step)
    return LocalFilterResult(out, True, n_bad, not bool(still.any()), detours, failed)
