"""Collision scene for the planner: FCL objects, analytic distances and an inflated occupancy grid.

The scene is rebuilt when a ``scene`` message arrives (about 1 Hz) and queried every cycle, so
everything that depends only on the obstacles (FCL objects, local frames, the occupancy grid) is
built once in :class:`Scene` and the per-query work is kept small.

Two distance back-ends are used on purpose:

* FCL (``python-fcl``) for the swept-sphere line-of-sight test (a capsule along the segment), the
  exact primitive-vs-primitive test the paper describes.
* Closed-form signed distance functions of the MuJoCo primitives, vectorized over many points, for
  the optimizer and the fine clearance checks, where a per-point FCL call would dominate the time.
  Tests check that both agree.

The arm beyond the hand (``arm``: capsules given as offsets from the TCP, from the ``scene``
message) is folded into the same queries: each capsule is covered by spheres, and each sphere
(offset o, radius r) turns every obstacle into a copy shifted by -o and grown by r - r_ee. A
TCP position clear of every copy by the clearance r_ee + s_m keeps that sphere clear by s_m, so
every query that treats the hand as a sphere (distances, grid, swept-sphere test) keeps the
whole arm clear without a change of its own. The offsets hold for the arm's shape when the
scene was sent: translation only, refreshed by the sender as the arm moves.

Work per message is bounded by :class:`SceneParams`' caps (``max_obstacles``, ``max_grid_cells``,
``max_grid_evals``, ``max_check_samples``, ``max_arm_spheres``): a scene or a query beyond one raises
:class:`WorkCapExceeded` before anything of that size is allocated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import fcl
import numpy as np
from scipy import ndimage

from common.config import DEFAULT_LIMITS
from common.geometry import quat_to_matrix

__all__ = [
    "Obstacle",
    "OccupancyGrid",
    "Scene",
    "SceneParams",
    "WorkCapExceeded",
    "arm_spheres",
    "parse_arm",
    "parse_obstacles",
]


_DIRS = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float
)
_DIRS /= np.linalg.norm(_DIRS, axis=1, keepdims=True)

_SIZE_LEN = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}
#: points per block when the grid is built (bounds the build's temporaries whatever the grid size)
_BUILD_BLOCK = 1 << 16
#: points x obstacle copies of the bounding-sphere table a distance query may build (32 MB)
_PRUNE_MAX = 1 << 22


class WorkCapExceeded(ValueError):
    """A scene or query needs more work than a cap allows; refused before the work is done.

    ``cap`` names the cap (``"obstacles"``, ``"grid_cells"``, ``"grid_evals"``,
    ``"check_samples"``, or one of :class:`~services.planner.ego.EgoParams`' caps), ``need`` is
    what the input asked for and ``limit`` the cap's value. A ValueError, so callers that treat
    bad input as a ValueError keep working.
    """

    def __init__(self, cap: str, need: float, limit: float) -> None:
        self.cap = cap
        self.need = float(need)
        self.limit = float(limit)
        super().__init__(f"work cap {cap}: needs {self.need:.4g}, cap {self.limit:.4g}")


@dataclass(frozen=True)
class Obstacle:
    """One obstacle in MuJoCo size semantics (see the shared conventions)."""

    kind: str
    pos: np.ndarray  # (3,)
    quat: np.ndarray  # (4,) wxyz, normalized
    size: np.ndarray  # box: half-extents (3); sphere: [r]; cylinder/capsule: [r, half-length]

    @property
    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.quat)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "pos": self.pos.tolist(),
            "quat": self.quat.tolist(),
            "size": self.size.tolist(),
        }


def _as_vec(x: Any, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite numbers, got {x!r}")
    return a


def parse_obstacles(obstacles: Iterable[Mapping[str, Any] | Obstacle] | None) -> list[Obstacle]:
    """Validate a list of obstacle dicts ``{"kind", "pos", "quat", "size"}`` into :class:`Obstacle`."""
    out: list[Obstacle] = []
    for k, ob in enumerate(obstacles or []):
        if isinstance(ob, Obstacle):
            out.append(ob)
            continue
        if not isinstance(ob, Mapping):
            raise ValueError(f"obstacles[{k}] must be a mapping, got {type(ob).__name__}")
        kind = ob.get("kind")
        if kind not in _SIZE_LEN:
            raise ValueError(f"obstacles[{k}].kind must be one of {sorted(_SIZE_LEN)}, got {kind!r}")
        pos = _as_vec(ob.get("pos"), 3, f"obstacles[{k}].pos")
        quat = _as_vec(ob.get("quat", (1.0, 0.0, 0.0, 0.0)), 4, f"obstacles[{k}].quat")
        qn = np.linalg.norm(quat)
        if qn < 1e-9:
            raise ValueError(f"obstacles[{k}].quat must be non-zero")
        size = np.asarray(ob.get("size"), dtype=np.float64).reshape(-1)
        need = _SIZE_LEN[kind]
        if size.shape[0] < need or not np.all(np.isfinite(size[:need])):
            raise ValueError(f"obstacles[{k}].size for {kind} needs {need} finite numbers, got {ob.get('size')!r}")
        size = size[:need].copy()
        if np.any(size <= 0):
            raise ValueError(f"obstacles[{k}].size must be positive, got {size.tolist()}")
        out.append(Obstacle(kind=kind, pos=pos, quat=quat / qn, size=size))
    return out


def parse_arm(parts: Iterable[Any] | None) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Arm parts as ``(a, b, radius)``: mappings ``{"a", "b", "radius"}`` (the ``scene`` message's
    ``ArmPart``) or triples; a and b are offsets from the TCP (m), radius > 0."""
    out = []
    for k, part in enumerate(parts or []):
        if isinstance(part, Mapping):
            a, b, r = part.get("a"), part.get("b"), part.get("radius")
        elif hasattr(part, "radius"):
            a, b, r = part.a, part.b, part.radius
        else:
            a, b, r = part
        a = _as_vec(a, 3, f"arm[{k}].a")
        b = _as_vec(b, 3, f"arm[{k}].b")
        r = float(r)
        if not (np.isfinite(r) and r > 0):
            raise ValueError(f"arm[{k}].radius must be positive, got {r}")
        out.append((a, b, r))
    return out


def arm_spheres(
    parts, r_ee: float, max_spheres: int | None = None, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (offsets (K, 3), radii (K,)) whose union covers the capsules ``parts``.

    Centres every h <= r along each segment, ends included, with radius sqrt(r^2 + (h/2)^2):
    a point within r of the segment is within r of its nearest axis point, which is within h/2
    of a centre along the axis. Spheres that, grown by ``margin``, lie inside the hand sphere
    (centre 0, ``r_ee``), or inside another sphere (where parts meet), are dropped. More than
    ``max_spheres`` after the drops, or 4 x that before them (checked first), raises
    :class:`WorkCapExceeded`.
    """
    caps = parse_arm(parts)
    counts = [max(1, int(np.ceil(float(np.linalg.norm(b - a)) / r - 1e-9))) for a, b, r in caps]
    need = sum(n + 1 for n in counts)
    # before anything of that size is built: the merge below removes about half (parts meet at
    # joints, and the hand sphere holds the fingers), so the raw count may be up to 4 x the cap
    if max_spheres is not None and need > 4 * max_spheres:
        raise WorkCapExceeded("arm_spheres", need, 4 * max_spheres)
    offs, rads = [], []
    for (a, b, r), n in zip(caps, counts):
        length = float(np.linalg.norm(b - a))
        h = length / n
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        offs.append(a + t * (b - a))
        rads.append(np.full(n + 1, np.hypot(r, 0.5 * h)))
    if not offs:
        return np.zeros((0, 3)), np.zeros(0)
    o, rr = np.concatenate(offs), np.concatenate(rads)
    keep = np.linalg.norm(o, axis=1) + rr + float(margin) > float(r_ee) + 1e-12
    o, rr = o[keep], rr[keep]
    # parts meet at joints: drop a sphere that a kept one contains
    kept: list[int] = []
    for i in range(len(rr)):
        inside = [np.linalg.norm(o[i] - o[j]) + rr[i] <= rr[j] + 1e-9 for j in kept]
        if any(inside):
            continue
        kept = [j for j in kept if np.linalg.norm(o[j] - o[i]) + rr[j] > rr[i] + 1e-9] + [i]
    kept.sort()
    if max_spheres is not None and len(kept) > max_spheres:
        raise WorkCapExceeded("arm_spheres", len(kept), max_spheres)
    return o[kept], rr[kept]


def _fcl_geometry(ob: Obstacle):
    s = ob.size
    if ob.kind == "box":
        return fcl.Box(*(2.0 * s))
    if ob.kind == "sphere":
        return fcl.Sphere(float(s[0]))
    if ob.kind == "cylinder":
        return fcl.Cylinder(float(s[0]), float(2.0 * s[1]))
    return fcl.Capsule(float(s[0]), float(2.0 * s[1]))


def _sdf_local(kind: str, size: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed distance of points ``q`` (M, 3) given in the obstacle's frame (negative inside)."""
    if kind == "sphere":
        return np.linalg.norm(q, axis=1) - size[0]
    if kind == "box":
        d = np.abs(q) - size
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
        inside = np.minimum(d.max(axis=1), 0.0)
        return outside + inside
    if kind == "cylinder":
        d = np.stack([np.hypot(q[:, 0], q[:, 1]) - size[0], np.abs(q[:, 2]) - size[1]], axis=1)
        return np.minimum(d.max(axis=1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=1)
    # capsule: distance to the axis segment minus the radius
    zc = np.clip(q[:, 2], -size[1], size[1])
    return np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2 + (q[:, 2] - zc) ** 2) - size[0]


@dataclass(frozen=True)
class SceneParams:
    """Geometry parameters of the planner's collision model."""

    #: the hand as a sphere around the TCP (m): the palm is 20 cm wide across the fingers, so a
    #: 5 cm sphere let it hit obstacles the plan was clear of (153 contact onsets in 20 obstacle
    #: episodes against 57 with 9 cm; reports/architecture_history.md §7)
    r_ee: float = 0.09
    s_m: float = 0.03  # safety margin beyond the sphere
    #: margin each arm part keeps beyond its radius, on top of s_m (the policy filter's: it
    #: keeps the hand sphere with no margin, so that a grasp beside an obstacle stays possible)
    arm_margin: float = 0.0
    resolution: float = 0.02  # occupancy grid cell size
    #: workspace box (end-effector limits): the stack's ``limits.workspace_lo/hi``
    lo: tuple[float, float, float] = tuple(DEFAULT_LIMITS.workspace_lo)
    hi: tuple[float, float, float] = tuple(DEFAULT_LIMITS.workspace_hi)
    #: work caps (see docs/ARCHITECTURE.md, "Work caps"). The default workspace at 0.02 m is
    #: 28 x 46 x 30 = 38,640 cells; 500,000 also holds it at 0.01 m (300,664) and keeps a grid's
    #: arrays, the A* tables included, under ~40 MB
    max_grid_cells: int = 500_000
    #: the message's own bound on obstacles: distance queries cost one pass per obstacle
    max_obstacles: int = 64
    #: cell-obstacle distance evaluations to build the grid: each obstacle is evaluated on the
    #: cells within its reach (bounding radius + inflation) only. 2e6 is about 50 obstacles that
    #: each cover the whole default grid (~0.4 s of CPU); 64 boxes of 10 cm take ~0.26e6
    max_grid_evals: int = 2_000_000
    #: points sampled by one polyline clearance check (each is one distance per obstacle); the
    #: planner's checks inside the workspace take a few thousand
    max_check_samples: int = 65_536
    #: spheres covering the arm parts: every distance query costs one pass per obstacle and sphere
    max_arm_spheres: int = 48
    #: obstacles x (1 + arm spheres): the passes of one distance query (the simulator's arm and
    #: two obstacles: 60); the two caps above allow 3,136
    max_obstacle_copies: int = 512

    def __post_init__(self) -> None:
        for name in ("r_ee", "resolution"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        for name in ("s_m", "arm_margin"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ValueError(f"lo/hi must be 3-vectors with hi > lo, got lo={self.lo} hi={self.hi}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"lo/hi must be finite, got lo={self.lo} hi={self.hi}")
        for name in (
            "max_grid_cells",
            "max_obstacles",
            "max_grid_evals",
            "max_check_samples",
            "max_arm_spheres",
            "max_obstacle_copies",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")

    @property
    def clearance(self) -> float:
        """Required distance from the end-effector centre to any obstacle: r_ee + s_m."""
        return self.r_ee + self.s_m

    def grid_extent(self) -> np.ndarray:
        """Cells per axis of the occupancy grid, as floats (huge workspaces do not overflow)."""
        span = np.asarray(self.hi, float) - np.asarray(self.lo, float)
        return np.floor(span / float(self.resolution) + 1e-9) + 1.0

    @property
    def grid_cells(self) -> float:
        """Number of cells of the occupancy grid (a float: it is compared to the cap first)."""
        return float(np.prod(self.grid_extent()))


@dataclass
class OccupancyGrid:
    """Boolean grid over the workspace; cell (i, j, k) has its centre at ``origin + (i, j, k) * res``.

    ``occupied`` marks cells whose centre is closer than ``inflation`` to an obstacle.
    ``blocked_padded`` is the same grid with a one-cell occupied border so that neighbour indices of
    any interior cell stay in range without bounds checks (used by A*); ``components`` labels the
    26-connected free regions.
    """

    origin: np.ndarray  # (3,)
    resolution: float
    occupied: np.ndarray  # (nx, ny, nz) bool
    inflation: float
    blocked_padded: np.ndarray = field(repr=False, default=None)  # (nx+2, ny+2, nz+2) bool
    components: np.ndarray = field(repr=False, default=None)  # (nx, ny, nz) int32, 0 = occupied

    def __post_init__(self) -> None:
        if self.blocked_padded is None:
            self.blocked_padded = np.pad(self.occupied, 1, constant_values=True)
        if self.components is None:
            # 26-connected free-space components: A* answers "no_path" at once across components.
            self.components = ndimage.label(~self.occupied, structure=np.ones((3, 3, 3), bool))[0]

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.occupied.shape)  # type: ignore[return-value]

    def world_to_index(self, p: np.ndarray) -> np.ndarray:
        """Nearest cell index of points (..., 3) (may lie outside the grid)."""
        return np.rint((np.asarray(p, float) - self.origin) / self.resolution).astype(np.int64)

    def index_to_world(self, idx: np.ndarray) -> np.ndarray:
        return self.origin + np.asarray(idx, float) * self.resolution

    def in_bounds(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx)
        return np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)

    def is_free_index(self, idx: np.ndarray) -> np.ndarray:
        idx = np.atleast_2d(idx)
        ok = self.in_bounds(idx)
        out = np.zeros(idx.shape[0], dtype=bool)
        if np.any(ok):
            i = idx[ok]
            out[ok] = ~self.occupied[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def is_free(self, p: np.ndarray) -> np.ndarray:
        """Whether the nearest cell of each point (M, 3) is inside the grid and free."""
        return self.is_free_index(self.world_to_index(np.atleast_2d(p)))


class Scene:
    """Obstacles + workspace, with FCL objects, analytic distances and the inflated grid.

    Build once per ``scene`` message; all queries are read-only.
    """

    def __init__(
        self,
        obstacles: Iterable[Mapping[str, Any] | Obstacle] | None = (),
        params: SceneParams | None = None,
        *,
        build_grid: bool = True,
        arm: Iterable[Any] | None = (),
    ) -> None:
        self.params = params or SceneParams()
        self.obstacles: list[Obstacle] = parse_obstacles(obstacles)
        if len(self.obstacles) > self.params.max_obstacles:
            raise WorkCapExceeded("obstacles", len(self.obstacles), self.params.max_obstacles)
        if build_grid and not self.params.grid_cells <= self.params.max_grid_cells:
            raise WorkCapExceeded("grid_cells", self.params.grid_cells, self.params.max_grid_cells)
        self.lo = np.asarray(self.params.lo, dtype=np.float64)
        self.hi = np.asarray(self.params.hi, dtype=np.float64)
        # the hand sphere (offset 0, pad 0), then the spheres covering the arm parts
        prm = self.params
        offs, rads = arm_spheres(arm, prm.r_ee, prm.max_arm_spheres, margin=prm.arm_margin)
        copies_need = len(self.obstacles) * (1 + len(rads))
        if copies_need > self.params.max_obstacle_copies:
            raise WorkCapExceeded("obstacle_copies", copies_need, self.params.max_obstacle_copies)
        self.arm_offsets = np.vstack([np.zeros((1, 3)), offs])
        self.arm_pads = np.concatenate([[0.0], rads + prm.arm_margin - prm.r_ee])
        # One copy of each obstacle per sphere, shifted by -offset, with the sphere's pad (the
        # distance it must keep beyond the hand sphere's): q_local = (p - pos) @ R, sdf - pad.
        copies = [(ob, ob.pos - o, pad) for o, pad in zip(self.arm_offsets, self.arm_pads) for ob in self.obstacles]
        self._frames = [(ob.kind, ob.size, pos, ob.rotation, pad) for ob, pos, pad in copies]
        self._pads = np.array([pad for _, _, pad in copies])
        self._fcl_objs = [
            fcl.CollisionObject(_fcl_geometry(ob), fcl.Transform(ob.rotation, pos)) for ob, pos, _ in copies
        ]
        # Bounding spheres let the swept-sphere test skip FCL for obstacles far from the segment.
        self._centres = np.array([pos for _, pos, _ in copies]).reshape(-1, 3)
        self._bound_r = np.array([_bounding_radius(ob) for ob, _, _ in copies])
        self._creq = fcl.CollisionRequest()
        self._dreq = fcl.DistanceRequest()
        self.grid: OccupancyGrid | None = None
        if build_grid:
            blocks = self._grid_blocks()
            evals = float(sum(np.prod(b - a + 1) for a, b in blocks if b is not None))
            if not evals <= self.params.max_grid_evals:
                raise WorkCapExceeded("grid_evals", evals, self.params.max_grid_evals)
            self.grid = self._build_grid(blocks)

    # ------------------------------------------------------------------ distances
    def __len__(self) -> int:
        return len(self.obstacles)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Min signed distance (M,) from points (M, 3) to the obstacle surfaces; +inf with no obstacles."""
        p = np.asarray(points, dtype=np.float64)
        single = p.ndim == 1
        p = np.atleast_2d(p)
        if p.shape[-1] != 3:
            raise ValueError(f"points must have shape (M, 3), got {p.shape}")
        d = np.full(p.shape[0], np.inf)
        # the hand sphere alone, or a query too large for the bound's (points x copies) table:
        # every frame in turn
        if len(self._frames) <= len(self.obstacles) or p.shape[0] * len(self._frames) > _PRUNE_MAX:
            for kind, size, pos, R, pad in self._frames:
                np.minimum(d, _sdf_local(kind, size, (p - pos) @ R) - pad, out=d)
            return d[0] if single else d
        # With the arm's copies, a copy's bounding sphere bounds its distance from below
        # (|p - c| - bound - pad): nearest copies first, and each only where it can still win.
        lb = np.linalg.norm(p[:, None, :] - self._centres[None], axis=2) - (self._bound_r + self._pads)[None]
        for k in np.argsort(lb.min(axis=0)):
            kind, size, pos, R, pad = self._frames[k]
            m = lb[:, k] < d
            if m.all():
                np.minimum(d, _sdf_local(kind, size, (p - pos) @ R) - pad, out=d)
            elif m.any():
                d[m] = np.minimum(d[m], _sdf_local(kind, size, (p[m] - pos) @ R) - pad)
        return d[0] if single else d

    def signed_distance_each(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (M, n_obstacles) from each point to each obstacle (and its arm copies)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        if not self._frames:
            return np.zeros((p.shape[0], 0))
        each = np.stack([_sdf_local(k, s, (p - pos) @ R) - pad for k, s, pos, R, pad in self._frames], axis=1)
        return each.reshape(p.shape[0], -1, len(self.obstacles)).min(axis=1)

    def distance_gradient(self, points: np.ndarray, eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (M,) and its unit gradient (M, 3) by central differences (vectorized)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        m = p.shape[0]
        offs = np.concatenate([np.eye(3), -np.eye(3)]) * eps
        probe = (p[:, None, :] + offs[None]).reshape(-1, 3)
        dd = self.signed_distance(np.concatenate([p, probe])).astype(np.float64)
        d0, dp = dd[:m], dd[m:].reshape(m, 6)
        g = (dp[:, :3] - dp[:, 3:]) / (2 * eps)
        g = np.where(np.isfinite(g), g, 0.0)
        n = np.linalg.norm(g, axis=1)
        weak = np.isfinite(d0) & (n < 0.5)
        if weak.any():
            # Ridges of the distance field (e.g. a box centre) cancel the central difference:
            # take the probe direction that increases the distance most instead.
            h = 2.0 * self.params.resolution
            pw = p[weak]
            probe = (pw[:, None, :] + h * _DIRS[None]).reshape(-1, 3)
            gain = self.signed_distance(probe).reshape(pw.shape[0], -1)
            g[weak] = _DIRS[np.argmax(gain, axis=1)]
            n[weak] = 1.0
        g = np.where(n[:, None] > 1e-9, g / np.maximum(n, 1e-12)[:, None], 0.0)
        return d0, g

    def fcl_distance(self, point: np.ndarray, radius: float = 0.0) -> float:
        """FCL distance from a sphere (point, radius) to the nearest obstacle, less the arm pads
        (used as a cross-check of :meth:`signed_distance`)."""
        p = _as_vec(point, 3, "point")
        if not self._fcl_objs:
            return float("inf")
        s = fcl.CollisionObject(fcl.Sphere(max(float(radius), 1e-6)), fcl.Transform(p))
        best = float("inf")
        for o, pad in zip(self._fcl_objs, self._pads):
            best = min(best, fcl.distance(o, s, self._dreq, fcl.DistanceResult()) - pad)
        return best

    # ------------------------------------------------------------------ swept-sphere test
    def segment_collides(self, p0: np.ndarray, p1: np.ndarray, radius: float | None = None) -> bool:
        """Whether a sphere of ``radius`` (default r_ee) swept from p0 to p1 touches any obstacle.

        Uses one FCL capsule along the segment (a sphere when the segment is degenerate) per
        obstacle copy, its radius grown by the copy's arm pad: the arm's spheres sweep too.
        """
        a = _as_vec(p0, 3, "p0")
        b = _as_vec(p1, 3, "p1")
        r = self.params.r_ee if radius is None else float(radius)
        if not (r > 0):
            raise ValueError(f"radius must be positive, got {radius}")
        if not self._fcl_objs:
            return False
        d = b - a
        dd = float(d @ d)
        rel = self._centres - a
        s = np.clip(rel @ d / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(self._fcl_objs))
        reach = np.maximum(r + self._pads, 0.0)  # a pad below -r: that sphere is inside the swept one
        near = (np.linalg.norm(rel - s[:, None] * d, axis=1) <= self._bound_r + reach + 1e-9) & (reach > 0)
        if not near.any():
            return False
        length = float(np.sqrt(dd))
        objs: dict[float, Any] = {}  # one swept shape per distinct radius
        for k in np.nonzero(near)[0]:
            rk = float(reach[k])
            if rk not in objs:
                if length < 1e-9:
                    objs[rk] = fcl.CollisionObject(fcl.Sphere(rk), fcl.Transform(a))
                else:
                    tf = fcl.Transform(_z_to(d / length), 0.5 * (a + b))
                    objs[rk] = fcl.CollisionObject(fcl.Capsule(rk, length), tf)
            if fcl.collide(self._fcl_objs[k], objs[rk], self._creq, fcl.CollisionResult()) > 0:
                return True
        return False

    def line_of_sight(self, p0: np.ndarray, p1: np.ndarray, radius: float | None = None) -> bool:
        """True when the swept sphere from p0 to p1 is collision-free."""
        return not self.segment_collides(p0, p1, radius)

    def polyline_clearance(self, points: np.ndarray, step: float | None = None) -> np.ndarray:
        """Min signed distance along each segment of a polyline (K, 3), sampled every ``step`` metres.

        Returns (K-1,) values; the sampled minimum is an upper bound of the true minimum that is
        within ``step/2`` of it (distance functions are 1-Lipschitz). Each segment gets its own
        number of samples (ceil(length / step) + 1, ends included); more than
        ``params.max_check_samples`` in all raises :class:`WorkCapExceeded` (with no obstacles
        nothing is sampled: every value is +inf).
        """
        P = np.atleast_2d(np.asarray(points, dtype=np.float64))
        if P.shape[0] < 2:
            return np.zeros(0)
        h = self.params.resolution * 0.25 if step is None else float(step)
        if not (np.isfinite(h) and h > 0):
            raise ValueError(f"step must be positive, got {step}")
        if not self._frames:
            return np.full(P.shape[0] - 1, np.inf)
        seg = P[1:] - P[:-1]
        with np.errstate(over="ignore", invalid="ignore"):
            nf = np.maximum(1.0, np.ceil(np.linalg.norm(seg, axis=1) / h))
        need = float(np.sum(nf + 1.0))
        if not need <= self.params.max_check_samples:  # NaN (non-finite points) is refused too
            raise WorkCapExceeded("check_samples", need, self.params.max_check_samples)
        n = nf.astype(np.int64)
        cnt = n + 1
        first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        sid = np.repeat(np.arange(n.shape[0]), cnt)  # segment of each sample
        s = (np.arange(int(cnt.sum())) - first[sid]) / n[sid]
        d = self.signed_distance(P[:-1][sid] + s[:, None] * seg[sid])
        return np.minimum.reduceat(d, first)

    def in_workspace(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points, float))
        return np.all((p >= self.lo - tol) & (p <= self.hi + tol), axis=1)

    # ------------------------------------------------------------------ grid
    def _grid_blocks(self) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Per obstacle, the inclusive index box (i0, i1) of the cells it can occupy: those
        within its bounding radius + the inflation (+ one cell) of its centre; (i0, None)
        where that box misses the grid. Cells outside it are farther than the inflation."""
        res = float(self.params.resolution)
        top = self.params.grid_extent() - 1.0
        infl = self.params.clearance
        out = []
        for pos, r, pad in zip(self._centres, self._bound_r, self._pads):
            reach = r + infl + pad + res
            with np.errstate(over="ignore", invalid="ignore"):
                a = np.ceil((pos - reach - self.lo) / res)
                b = np.floor((pos + reach - self.lo) / res)
            a, b = np.clip(a, 0.0, top + 1.0), np.clip(b, -1.0, top)
            if np.any(b < a):
                out.append((a.astype(np.int64), None))
            else:
                out.append((a.astype(np.int64), b.astype(np.int64)))
        return out

    def _build_grid(self, blocks: list[tuple[np.ndarray, np.ndarray | None]]) -> OccupancyGrid:
        res = float(self.params.resolution)
        n = self.params.grid_extent().astype(np.int64)
        infl = self.params.clearance
        occ = np.zeros(tuple(n), dtype=bool)
        for (kind, size, pos, R, pad), (a, b) in zip(self._frames, blocks):
            if b is None:
                continue
            axes = [self.lo[i] + res * np.arange(a[i], b[i] + 1) for i in range(3)]
            plane = axes[1].size * axes[2].size
            rows = max(1, _BUILD_BLOCK // plane)  # x-slabs of about _BUILD_BLOCK points
            for k in range(0, axes[0].size, rows):
                X, Y, Z = np.meshgrid(axes[0][k : k + rows], axes[1], axes[2], indexing="ij")
                pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
                hit = (_sdf_local(kind, size, (pts - pos) @ R) - pad < infl).reshape(X.shape)
                i = a[0] + k
                occ[i : i + X.shape[0], a[1] : b[1] + 1, a[2] : b[2] + 1] |= hit
        return OccupancyGrid(origin=self.lo.copy(), resolution=res, occupied=occ, inflation=infl)


def _bounding_radius(ob: Obstacle) -> float:
    s = ob.size
    if ob.kind == "box":
        return float(np.linalg.norm(s))
    if ob.kind == "sphere":
        return float(s[0])
    if ob.kind == "cylinder":
        return float(np.hypot(s[0], s[1]))
    return float(s[0] + s[1])


def _z_to(u: np.ndarray) -> np.ndarray:
    """A rotation matrix whose z axis is the unit vector ``u``."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, u))
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, u)
    s2 = float(np.dot(v, v))
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K * ((1.0 - c) / s2)


def obstacles_from_sequence(obstacles: Sequence[Obstacle]) -> list[dict[str, Any]]:
    """Dicts for a list of :class:`Obstacle` (inverse of :func:`parse_obstacles`)."""
    return [ob.to_dict() for ob in obstacles]
