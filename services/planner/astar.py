"""26-connected A* on the planner's inflated occupancy grid.

Deterministic: ties in the open list are broken by insertion order, and the only bounds are a node
expansion count and an optional caller-supplied budget predicate (checked every ``check_every``
expansions), so with the node bound binding first the result never depends on timing.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Callable

import numpy as np

from services.planner.collision import OccupancyGrid

__all__ = ["AStarParams", "AStarResult", "astar", "astar_world", "nearest_free_index", "octile3d"]

_SQ2 = float(np.sqrt(2.0))
#: cells an A* endpoint in an occupied cell may move to reach a free one (the planner's and the
#: local filter's searches both snap this far)
SNAP_RADIUS = 6
_SQ3 = float(np.sqrt(3.0))


@dataclass(frozen=True)
class AStarParams:
    max_expansions: int = 20000  # node bound (deterministic)
    heuristic_weight: float = 1.0 + 1e-4  # slight tie-break toward the goal, as in EGO-Planner
    check_every: int = 256  # how often the optional budget predicate is consulted

    def __post_init__(self) -> None:
        if self.max_expansions < 1:
            raise ValueError(f"max_expansions must be >= 1, got {self.max_expansions}")
        if not (self.heuristic_weight >= 1.0):
            raise ValueError(f"heuristic_weight must be >= 1, got {self.heuristic_weight}")
        if self.check_every < 1:
            raise ValueError(f"check_every must be >= 1, got {self.check_every}")


@dataclass
class AStarResult:
    """``path`` is (K, 3) world points (cell centres, start first) or None; ``reason`` says why.

    reason: "ok" | "no_path" | "start_blocked" | "goal_blocked" | "budget".
    """

    path: np.ndarray | None
    reason: str
    expansions: int = 0
    cells: np.ndarray | None = None  # (K, 3) grid indices of the path

    @property
    def ok(self) -> bool:
        return self.path is not None


def octile3d(d: np.ndarray) -> np.ndarray:
    """Exact 26-connected grid distance for absolute index differences ``d`` (..., 3)."""
    s = np.sort(np.abs(d), axis=-1)
    d1, d2, d3 = s[..., 0], s[..., 1], s[..., 2]
    return _SQ3 * d1 + _SQ2 * (d2 - d1) + (d3 - d2)


def _offsets() -> tuple[np.ndarray, np.ndarray]:
    o = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)])
    return o, np.linalg.norm(o, axis=1)


_OFF, _OFF_COST = _offsets()


def _padded_coords(grid: OccupancyGrid) -> np.ndarray:
    """Flat-index -> (i, j, k) table (float) of the padded grid, cached on the grid object."""
    cache = getattr(grid, "_astar_coords", None)
    if cache is None:
        shp = grid.blocked_padded.shape
        I, J, K = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in shp), indexing="ij")
        cache = np.stack([I.ravel(), J.ravel(), K.ravel()], axis=1)
        grid._astar_coords = cache  # type: ignore[attr-defined]
    return cache


def nearest_free_index(grid: OccupancyGrid, idx: np.ndarray, max_radius: int = 4) -> np.ndarray | None:
    """Closest free cell (Euclidean in index space) within ``max_radius`` cells of ``idx``, or None."""
    idx = np.asarray(idx, dtype=np.int64)
    r = int(max_radius)
    rng = np.arange(-r, r + 1)
    D = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
    D = D[np.lexsort((D[:, 2], D[:, 1], D[:, 0], np.sum(D * D, axis=1)))]
    cand = idx + D
    free = grid.is_free_index(cand)
    if not np.any(free):
        return None
    return cand[int(np.argmax(free))]


def astar(
    grid: OccupancyGrid,
    start: np.ndarray,
    goal: np.ndarray,
    params: AStarParams | None = None,
    budget: Callable[[], bool] | None = None,
) -> AStarResult:
    """A* between two grid indices (3,) on ``grid``; returns an :class:`AStarResult`, never raises for no path.

    ``budget`` (optional) returns True when the caller's budget is exhausted; it is polled every
    ``params.check_every`` expansions and ends the search with reason "budget".
    """
    prm = params or AStarParams()
    s = np.asarray(start, dtype=np.int64).reshape(-1)
    g = np.asarray(goal, dtype=np.int64).reshape(-1)
    if s.shape != (3,) or g.shape != (3,):
        raise ValueError("start and goal must be 3 grid indices")
    if not grid.is_free_index(s)[0]:
        return AStarResult(None, "start_blocked")
    if not grid.is_free_index(g)[0]:
        return AStarResult(None, "goal_blocked")
    if grid.components[tuple(s)] != grid.components[tuple(g)]:
        return AStarResult(None, "no_path")

    shp = np.asarray(grid.blocked_padded.shape, dtype=np.int64)
    strides = np.array([shp[1] * shp[2], shp[2], 1], dtype=np.int64)
    noff = _OFF @ strides
    sf = int((s + 1) @ strides)
    gf = int((g + 1) @ strides)
    if sf == gf:
        return AStarResult(grid.index_to_world(s[None]), "ok", 0, s[None].copy())

    # "dead" = blocked or already expanded: one lookup per neighbour batch.
    dead = grid.blocked_padded.ravel().copy()
    coords = _padded_coords(grid)
    gscore = np.full(dead.size, np.inf)
    parent = np.full(dead.size, -1, dtype=np.int64)
    gscore[sf] = 0.0
    w = prm.heuristic_weight
    gpad = (g + 1).astype(np.float64)
    # octile-3D on sorted |d|: (sqrt3 - sqrt2) d_min + (sqrt2 - 1) d_mid + d_max, pre-scaled by w
    hw = w * np.array([_SQ3 - _SQ2, _SQ2 - 1.0, 1.0])

    def heur(f: np.ndarray) -> np.ndarray:
        d = np.abs(coords[f] - gpad)
        d.sort(axis=1)
        return d @ hw

    heap: list[tuple[float, int, int]] = [(float(heur(np.array([sf]))[0]), 0, sf)]
    counter = 1
    expansions = 0
    found = False
    while heap:
        _, _, cur = heapq.heappop(heap)
        if cur == gf:
            found = True
            break
        if dead[cur]:
            continue
        dead[cur] = True
        expansions += 1
        if expansions > prm.max_expansions:
            return AStarResult(None, "budget", expansions)
        if budget is not None and expansions % prm.check_every == 0 and budget():
            return AStarResult(None, "budget", expansions)
        nb = cur + noff
        tent = gscore[cur] + _OFF_COST
        better = (tent < gscore[nb]) & ~dead[nb]
        if not better.any():
            continue
        nb = nb[better]
        tent = tent[better]
        gscore[nb] = tent
        parent[nb] = cur
        f = tent + heur(nb)
        for fi, ni in zip(f.tolist(), nb.tolist()):
            heapq.heappush(heap, (fi, counter, ni))
            counter += 1
    if not found:
        return AStarResult(None, "no_path", expansions)
    chain = [gf]
    while chain[-1] != sf:
        chain.append(int(parent[chain[-1]]))
    ch = np.array(chain[::-1], dtype=np.int64)
    cells = _padded_coords(grid)[ch].astype(np.int64) - 1
    return AStarResult(grid.index_to_world(cells), "ok", expansions, cells)


def astar_world(
    grid: OccupancyGrid,
    start: np.ndarray,
    goal: np.ndarray,
    params: AStarParams | None = None,
    budget: Callable[[], bool] | None = None,
    snap_radius: int = 0,
) -> AStarResult:
    """A* between world points (their nearest cells).

    Endpoints in occupied cells are moved to the nearest free cell within ``snap_radius`` cells
    (0 = no snapping). The path holds cell centres only; callers add the exact endpoints if needed.
    """
    si = grid.world_to_index(np.asarray(start, float))
    gi = grid.world_to_index(np.asarray(goal, float))
    if snap_radius > 0:
        if not grid.is_free_index(si)[0]:
            alt = nearest_free_index(grid, si, snap_radius)
            if alt is None:
                return AStarResult(None, "start_blocked")
            si = alt
        if not grid.is_free_index(gi)[0]:
            alt = nearest_free_index(grid, gi, snap_radius)
            if alt is None:
                return AStarResult(None, "goal_blocked")
            gi = alt
    return astar(grid, si, gi, params, budget)
