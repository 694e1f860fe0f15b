"""Planner benchmark: plan time and success on fixed, seeded sets of obstacle scenes, per class.

Classes (:func:`make_scene_set`): ``rest`` (1-3 obstacles across the line between a random start
and goal, start at rest), ``moving`` (the same kind of scene from a moving start heading for the
goal, as a splice onto a committed plan), ``goal_near`` (the goal beside one or two obstacles,
often inside the clearance), ``narrow_gap`` (a slit in a wall or a gap between two pillars, some
too narrow) and ``clutter`` (6-12 obstacles). Whether a problem is feasible is decided without the
planner (:func:`feasibility`); success rates are over feasible problems, and the infeasible ones
must be refused. A plan counts as a success when, sampled finely and checked independently of the
planner's own check, it keeps r_ee + s_m clearance from every obstacle, stays within the per-axis
velocity/acceleration limits, starts at the start state (position, and for a moving start its
velocity and acceleration) and ends within 1 cm of the goal (for a goal inside the clearance,
within ``goal_push_max`` of it).

The planner is the deployed one: scene geometry (r_ee, s_m, grid resolution, workspace), limits
and EGO parameters come from the stack file's ``services.planner.params`` through the function
the planner service uses (``services.planner.server.algorithm_params``); ``--config`` and
``--param planner.KEY=VALUE`` select others. The JSON output lists them under ``config``.

Usage: ``lago bench planner [--scenes 40] [--seed 0] [--classes rest,moving,...] [--config FILE]
[--param planner.r_ee=0.05] [--json]`` (``--scenes`` per class).
"""

from __future__ import annotations

import os

# scipy's L-BFGS-B calls threaded OpenBLAS kernels on tiny matrices; on a busy 2-core host the
# threads spin against each other and a few-ms solve takes 100+ ms. Only effective when this
# module is imported before numpy (as by the CLI); a planner service should set it in its env.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from services.planner.astar import astar_world
from services.planner.collision import Scene, SceneParams
from services.planner.ego import GOAL_PUSH_MARGIN, EgoParams, Limits, plan

__all__ = ["CLASSES", "make_scenes", "make_scene_set", "feasibility", "verify_plan", "run", "main"]


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _random_obstacle(rng: np.random.Generator, pos: np.ndarray) -> dict[str, Any]:
    kind = ["box", "sphere", "cylinder", "capsule"][int(rng.integers(4))]
    if kind == "box":
        size = rng.uniform(0.02, 0.07, size=3)
    elif kind == "sphere":
        size = np.array([rng.uniform(0.03, 0.07)])
    elif kind == "cylinder":
        size = np.array([rng.uniform(0.02, 0.05), rng.uniform(0.03, 0.10)])
    else:
        size = np.array([rng.uniform(0.02, 0.04), rng.uniform(0.03, 0.08)])
    return {"kind": kind, "pos": pos.tolist(), "quat": _random_quat(rng).tolist(), "size": size.tolist()}


def make_scenes(n_scenes: int = 100, seed: int = 0, params: SceneParams | None = None) -> list[dict[str, Any]]:
    """Deterministic list of ``{"start", "goal", "obstacles"}`` problems that have a grid path."""
    sp = params or SceneParams()
    rng = np.random.default_rng(seed)
    lo = np.asarray(sp.lo) + 0.08
    hi = np.asarray(sp.hi) - 0.08
    out: list[dict[str, Any]] = []
    attempts = 0
    while len(out) < n_scenes:
        attempts += 1
        if attempts > 50 * n_scenes:
            raise RuntimeError("could not generate enough feasible scenes")
        start = rng.uniform(lo, hi)
        goal = rng.uniform(lo, hi)
        if np.linalg.norm(goal - start) < 0.3:
            continue
        u = (goal - start) / np.linalg.norm(goal - start)
        obs = []
        for _ in range(int(rng.integers(1, 4))):
            f = rng.uniform(0.3, 0.7)
            off = rng.normal(scale=0.02, size=3)
            off -= np.dot(off, u) * u
            obs.append(_random_obstacle(rng, start + f * (goal - start) + off))
        scene = Scene(obs, sp)
        margin = sp.clearance + 0.02
        if float(np.min(scene.signed_distance(np.stack([start, goal])))) < margin:
            continue
        if not astar_world(scene.grid, start, goal).ok:
            continue
        out.append({"start": start, "goal": goal, "obstacles": obs})
    return out


#: scene classes of :func:`make_scene_set`, in report order
CLASSES = ("rest", "moving", "goal_near", "narrow_gap", "clutter")
#: moving starts: per-axis speed and acceleration bounds (a splice onto a committed plan)
MOVING_V = 0.4
MOVING_A = 1.0


def _free_pair(rng, lo, hi, min_dist):
    while True:
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        if np.linalg.norm(b - a) >= min_dist:
            return a, b


def _across_line(rng, start, goal, k):
    u = (goal - start) / np.linalg.norm(goal - start)
    obs = []
    for _ in range(k):
        f = rng.uniform(0.3, 0.7)
        off = rng.normal(scale=0.02, size=3)
        off -= np.dot(off, u) * u
        obs.append(_random_obstacle(rng, start + f * (goal - start) + off))
    return obs


def _box(pos, half) -> dict[str, Any]:
    return {"kind": "box", "pos": list(map(float, pos)), "quat": [1.0, 0.0, 0.0, 0.0], "size": list(map(float, half))}


def _gen_goal_near(rng, sp: SceneParams, lo, hi):
    """Goal beside one obstacle or in the corner of two, 0.8 r_ee .. clearance + 1 cm from them
    (inside the clearance: the planner must push it out), plus 0-2 obstacles across the line."""
    start, goal = _free_pair(rng, lo, hi, 0.3)
    obs = _across_line(rng, start, goal, int(rng.integers(0, 3)))
    for _ in range(int(rng.integers(1, 3))):
        half = rng.uniform(0.02, 0.06, size=3)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        gap = rng.uniform(0.8 * sp.r_ee, sp.clearance + 0.01)
        # an axis-aligned box whose face nearest the goal is `gap` away along the axis of n
        ax = int(np.argmax(np.abs(n)))
        pos = goal.copy()
        pos[ax] += np.sign(n[ax]) * (gap + half[ax])
        pos += rng.uniform(-0.5, 0.5, size=3) * half * (np.arange(3) != ax)
        obs.append(_box(pos, half))
    return start, goal, obs


def _gen_narrow_gap(rng, sp: SceneParams, lo, hi):
    """A wall across y with one slit (vertical or horizontal) whose free width for the hand
    centre is -2..+6 cm, or two pillars either side of the line with such a gap."""
    wlo, whi = np.asarray(sp.lo, float), np.asarray(sp.hi, float)
    free_w = rng.uniform(-0.02, 0.06)
    width = 2 * sp.clearance + free_w  # surface-to-surface
    y_w = rng.uniform(-0.1, 0.1)
    start = rng.uniform(lo, hi)
    goal = rng.uniform(lo, hi)
    start[1] = rng.uniform(lo[1], y_w - 0.2)
    goal[1] = rng.uniform(y_w + 0.2, hi[1])
    if rng.random() < 0.6:
        ax = int(rng.choice([0, 2]))  # the slit is narrow along x (vertical slit) or z
        c = rng.uniform(lo[ax] + 0.05, hi[ax] - 0.05)
        obs = []
        big = 0.5 * (whi - wlo) + 0.2
        mid = 0.5 * (whi + wlo)
        for side in (-1, 1):
            edge = c + side * width / 2
            far = whi[ax] + 0.2 if side > 0 else wlo[ax] - 0.2
            half = big.copy()
            pos = mid.copy()
            half[1], pos[1] = 0.02, y_w
            half[ax] = abs(far - edge) / 2
            pos[ax] = (far + edge) / 2
            obs.append(_box(pos, half))
    else:
        # two pillars (z-cylinders) straddling the start-goal line at mid-way
        m = 0.5 * (start + goal)
        d = goal - start
        perp = np.array([-d[1], d[0], 0.0])
        perp /= max(np.linalg.norm(perp), 1e-9)
        r = rng.uniform(0.02, 0.05)
        obs = [
            {
                "kind": "cylinder",
                "pos": (m + s * perp * (width / 2 + r)).tolist(),
                "quat": [1.0, 0.0, 0.0, 0.0],
                "size": [float(r), 0.4],
            }
            for s in (-1, 1)
        ]
    return start, goal, obs


def _gen_clutter(rng, sp: SceneParams, lo, hi):
    """6-12 random obstacles in the box around the start-goal segment."""
    start, goal = _free_pair(rng, lo, hi, 0.3)
    blo = np.maximum(np.minimum(start, goal) - 0.1, sp.lo)
    bhi = np.minimum(np.maximum(start, goal) + 0.1, sp.hi)
    obs = []
    ends = np.stack([start, goal])
    for _ in range(int(rng.integers(6, 13))):
        for _ in range(20):  # an obstacle that leaves the start and goal their clearance
            ob = _random_obstacle(rng, rng.uniform(blo, bhi))
            if float(np.min(Scene([ob], sp, build_grid=False).signed_distance(ends))) >= sp.clearance + 0.02:
                obs.append(ob)
                break
    return start, goal, obs


def _stop_path(p, v, a, a_brake, step=0.01):
    """Points of a per-axis braking manoeuvre from (p, v, a): acceleration ramps to -a_brake
    sign(v) (jerk bounded by a_brake / 0.1 s) and the axis rests once its speed reaches zero;
    integrated with time step ``step`` (s)."""
    pts = [p.copy()]
    p, v, a = p.astype(float).copy(), v.astype(float).copy(), a.astype(float).copy()
    moving = np.abs(v) > 1e-9
    for _ in range(400):
        if not moving.any():
            break
        target = -a_brake * np.sign(v)
        a = np.where(moving, a + np.clip(target - a, -a_brake * step / 0.1, a_brake * step / 0.1), 0.0)
        v_new = v + a * step
        stop = moving & (np.sign(v_new) != np.sign(v))
        v = np.where(stop, 0.0, v_new)
        moving &= ~stop
        p = p + v * step
        pts.append(p.copy())
    return np.array(pts)


def feasibility(scene: Scene, start, goal, start_v=None, start_a=None, goal_push_max: float = 0.0) -> dict:
    """Whether a scene can be solved, decided without the planner: the start and a goal (the
    given one, or the nearest point with the clearance within ``goal_push_max`` of it when the goal is
    inside the clearance; 5 mm lattice) have the clearance; a moving start can brake to rest along a path with
    the clearance (per axis at half the stack's a_max, see :func:`_stop_path`); A* on the grid
    inflated by the clearance joins the rest point to the goal."""
    thr = scene.params.clearance
    out = {"feasible": False, "why": ""}
    if float(scene.signed_distance(start)) < thr:
        out["why"] = "start_near_obstacle"
        return out
    g = np.asarray(goal, float)
    if float(scene.signed_distance(g)) < thr:
        h = 0.005  # a 5 mm lattice around the goal
        r = int(np.floor(goal_push_max / h))
        rng_ = h * np.arange(-r, r + 1)
        pts = g + np.stack(np.meshgrid(rng_, rng_, rng_, indexing="ij"), -1).reshape(-1, 3)
        near = (np.linalg.norm(pts - g, axis=1) <= goal_push_max) & scene.in_workspace(pts)
        pts = pts[near]
        d = scene.signed_distance(pts) if pts.size else np.zeros(0)
        ok = d >= thr + GOAL_PUSH_MARGIN  # as the planner pushes a goal out
        if not ok.any():
            out["why"] = "goal_blocked"
            return out
        cand = pts[ok][np.argsort(np.linalg.norm(pts[ok] - g, axis=1), kind="stable")]
        g = cand[0]
    rest = np.asarray(start, float)
    if start_v is not None and np.any(np.abs(start_v) > 0):
        path = _stop_path(
            rest,
            np.asarray(start_v, float),
            np.zeros(3) if start_a is None else np.asarray(start_a, float),
            0.5 * Limits().a_max,
        )
        if float(np.min(scene.signed_distance(path))) < thr or not np.all(scene.in_workspace(path)):
            out["why"] = "cannot_brake"
            return out
        rest = path[-1]
    # both ends have the clearance; their cells may still be marked occupied by the grid's
    # conservative inflation, so A* may move them by one cell
    if not astar_world(scene.grid, rest, g, snap_radius=1).ok:
        out["why"] = "no_path"
        return out
    out["feasible"] = True
    return out


def make_scene_set(
    n_per_class: int = 40,
    seed: int = 0,
    params: SceneParams | None = None,
    goal_push_max: float = EgoParams.goal_push_max,
    classes=CLASSES,
) -> list[dict[str, Any]]:
    """Deterministic benchmark problems, ``n_per_class`` of each class in ``classes``:

    * ``rest``: 1-3 obstacles across the start-goal line, start at rest (as :func:`make_scenes`);
    * ``moving``: the same kind of scene from a moving start heading for the goal, as a splice
      onto a committed plan gives (speed 0.2-0.6 m/s toward the goal plus 0.1 m/s noise per
      axis, clipped to |v| <= 0.4 m/s per axis; |a| <= 1 m/s^2 per axis);
    * ``goal_near``: the goal beside one or two obstacles, often inside the clearance;
    * ``narrow_gap``: a slit in a wall or a gap between two pillars, from 2 cm too narrow to
      6 cm wider than the hand sphere with its margin;
    * ``clutter``: 6-12 obstacles around the segment.

    Each problem is ``{"cls", "start", "goal", "start_v", "start_a", "obstacles", "feasible",
    "why"}``; ``feasible`` comes from :func:`feasibility`, not from the planner. Every class has
    its own generator stream (seeded from ``seed`` and the class), so adding scenes to one class
    leaves the others as they were. Infeasible problems are kept: the planner must refuse them.
    """
    sp = params or SceneParams()
    lo = np.asarray(sp.lo) + 0.08
    hi = np.asarray(sp.hi) - 0.08
    out: list[dict[str, Any]] = []
    gens = {
        "rest": None,
        "moving": None,
        "goal_near": _gen_goal_near,
        "narrow_gap": _gen_narrow_gap,
        "clutter": _gen_clutter,
    }
    for ci, cls in enumerate(CLASSES):
        if cls not in classes:
            continue
        rng = np.random.default_rng([seed, ci])
        got, attempts = 0, 0
        while got < n_per_class:
            attempts += 1
            if attempts > 100 * n_per_class:
                raise RuntimeError(f"could not generate enough {cls} scenes")
            v0 = np.zeros(3)
            a0 = np.zeros(3)
            if gens[cls] is None:
                start, goal = _free_pair(rng, lo, hi, 0.3)
                obs = _across_line(rng, start, goal, int(rng.integers(1, 4)))
                if cls == "moving":
                    # heading for the goal, as along the policy's chunk that the plan splices
                    # onto (the obstacles across the line are why the planner took over)
                    u = (goal - start) / np.linalg.norm(goal - start)
                    v0 = np.clip(rng.uniform(0.2, 0.6) * u + rng.normal(scale=0.1, size=3), -MOVING_V, MOVING_V)
                    a0 = rng.uniform(-MOVING_A, MOVING_A, size=3)
            else:
                start, goal, obs = gens[cls](rng, sp, lo, hi)
            scene = Scene(obs, sp, build_grid=False)
            # the start clear of every obstacle (the planner's start-near-obstacle mode is not
            # what these classes measure); the goal too, except where the class puts it near one
            if float(scene.signed_distance(start)) < sp.clearance + 0.02:
                continue
            if cls != "goal_near" and float(scene.signed_distance(goal)) < sp.clearance + 0.02:
                continue
            if cls == "goal_near" and float(scene.signed_distance(goal)) <= 0.0:
                continue
            scene = Scene(obs, sp)
            f = feasibility(scene, start, goal, v0, a0, goal_push_max if cls == "goal_near" else 0.0)
            if cls in ("rest", "moving") and not f["feasible"]:
                continue  # as make_scenes: these classes measure solvable problems only
            out.append(
                {
                    "cls": cls,
                    "start": start,
                    "goal": goal,
                    "start_v": v0,
                    "start_a": a0,
                    "obstacles": obs,
                    "feasible": bool(f["feasible"]),
                    "why": f["why"],
                }
            )
            got += 1
    return out


def verify_plan(
    res,
    scene: Scene,
    start: np.ndarray,
    goal: np.ndarray,
    limits: Limits,
    step: float = 0.002,
    start_v: np.ndarray | None = None,
    start_a: np.ndarray | None = None,
    goal_push_max: float = 0.0,
) -> dict:
    """Independent fine check of a plan result (see the module docstring). With ``start_v`` /
    ``start_a`` the curve must also start with that velocity and acceleration (a C^2 splice).
    With ``goal_push_max``, a goal inside the clearance may be replaced by an end point with the
    clearance at most that far from it."""
    nan = float("nan")
    out = {"ok": False, "clearance": nan, "vel_ratio": nan, "acc_ratio": nan, "end_err": nan}
    if not res.success or res.spline is None:
        return out
    sp = res.spline
    n = int(np.ceil(sp.duration * limits.v_max / step)) + 8 * sp.ctrl.shape[0]
    t = np.linspace(0.0, sp.duration, n)
    x = sp.evaluate(t)
    v = sp.evaluate(t, 1)
    a = sp.evaluate(t, 2)
    clear = float(np.min(scene.signed_distance(x)))
    out["clearance"] = clear
    out["vel_ratio"] = float(np.max(np.abs(v)) / limits.v_max)
    out["acc_ratio"] = float(np.max(np.abs(a)) / limits.a_max)
    out["end_err"] = float(np.linalg.norm(x[-1] - goal))
    start_err = float(np.linalg.norm(x[0] - start))
    goal_tol = 0.01
    if goal_push_max > 0 and float(scene.signed_distance(goal)) < scene.params.clearance:
        goal_tol = goal_push_max + 1e-6
    state_ok = True
    if start_v is not None:
        state_ok &= bool(np.linalg.norm(v[0] - np.asarray(start_v, float)) <= 1e-6)
    if start_a is not None:
        state_ok &= bool(np.linalg.norm(a[0] - np.asarray(start_a, float)) <= 1e-6)
    out["ok"] = bool(
        clear >= scene.params.clearance - 1e-9
        and out["vel_ratio"] <= 1.0 + 1e-3
        and out["acc_ratio"] <= 1.0 + 1e-3
        and out["end_err"] <= goal_tol
        and start_err <= 1e-6
        and state_ok
        and np.linalg.norm(res.positions[0] - start) <= 1e-6
    )
    return out


def deployed_params(cfg=None):
    """(PlannerParams, PlannerAlgoParams) of the stack config ``cfg`` (default: the one the
    service loads), built as the planner service builds them."""
    from common.config import load_config
    from lago.bench.deployed import service_params
    from services.planner.server import PlannerParams, algorithm_params

    cfg = cfg if cfg is not None else load_config()
    p = service_params(cfg, "planner", PlannerParams)
    return p, algorithm_params(cfg, p)


def _pct(x, q) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def run(n_scenes: int = 40, seed: int = 0, progress: bool = False, algo=None, classes=CLASSES) -> dict:
    """Plan every problem of :func:`make_scene_set` (``n_scenes`` per class); returns p50/p95
    plan time (ms) and the success rate (of feasible problems) overall and per class
    (``classes``), and the LOS check's p50 (us).

    Per class: ``success_rate`` over feasible problems, ``p50_ms`` / ``p95_ms`` over them,
    ``refused`` (infeasible problems the planner answered with a failure) and their
    ``refuse_p95_ms``; ``unsafe`` counts plans that claimed success but failed
    :func:`verify_plan` (must be 0). The ``moving`` class also reports ``rest_success_rate``:
    the same problems planned from rest.

    ``algo``: a ``services.planner.server.PlannerAlgoParams`` (default: the deployed planner's).
    """
    if n_scenes < 1:
        raise ValueError(f"n_scenes must be >= 1, got {n_scenes}")
    if algo is None:
        algo = deployed_params()[1]
    limits = algo.limits
    eparams = algo.ego
    problems = make_scene_set(n_scenes, seed, algo.scene, eparams.goal_push_max, classes)
    per: dict[str, dict[str, list]] = {}
    los_times: list[float] = []
    reasons: dict[str, int] = {}
    it = problems
    if progress:
        from tqdm import tqdm

        it = tqdm(problems, desc="planner bench", file=sys.stderr)
    for prob in it:
        cls = prob["cls"]
        acc = per.setdefault(cls, {k: [] for k in ("ms", "cpu", "ok", "feasible", "reason", "unsafe", "rest_ok")})
        scene = Scene(prob["obstacles"], algo.scene)  # built once per scene, as at the 1 Hz scene update
        for _ in range(3):
            t0 = time.perf_counter()
            scene.segment_collides(prob["start"], prob["goal"])
            los_times.append(time.perf_counter() - t0)
        moving = bool(np.any(prob["start_v"] != 0) or np.any(prob["start_a"] != 0))
        t0, c0 = time.perf_counter(), time.process_time()
        res = plan(
            prob["start"],
            prob["goal"],
            scene,
            start_v=prob["start_v"],
            start_a=prob["start_a"],
            limits=limits,
            params=eparams,
        )
        acc["ms"].append((time.perf_counter() - t0) * 1e3)
        acc["cpu"].append((time.process_time() - c0) * 1e3)
        push = eparams.goal_push_max if cls == "goal_near" else 0.0
        ver = verify_plan(
            res,
            scene,
            prob["start"],
            prob["goal"],
            limits,
            start_v=prob["start_v"],
            start_a=prob["start_a"],
            goal_push_max=push,
        )
        acc["ok"].append(ver["ok"])
        acc["unsafe"].append(bool(res.success and not ver["ok"]))
        # a verified plan proves the problem feasible even where the grid-based decision (one
        # cell of inflation error) said no
        acc["feasible"].append(bool(prob["feasible"] or ver["ok"]))
        key = "ok" if ver["ok"] else (res.reason if not res.success else "verify_failed")
        acc["reason"].append(key)
        reasons[key] = reasons.get(key, 0) + 1
        if moving:
            r0 = plan(prob["start"], prob["goal"], scene, limits=limits, params=eparams)
            acc["rest_ok"].append(verify_plan(r0, scene, prob["start"], prob["goal"], limits, goal_push_max=push)["ok"])
    out_cls: dict[str, dict] = {}
    all_ms, all_cpu, all_ok = [], [], []
    for cls in CLASSES:
        if cls not in per:
            continue
        a = {k: np.asarray(v) for k, v in per[cls].items()}
        f = a["feasible"].astype(bool)
        out_cls[cls] = {
            "scenes": int(f.size),
            "feasible": int(f.sum()),
            "success_rate": float(np.mean(a["ok"][f])) if f.any() else float("nan"),
            "p50_ms": _pct(a["ms"][f], 50),
            "p95_ms": _pct(a["ms"][f], 95),
            "cpu_p95_ms": _pct(a["cpu"][f], 95),
            "refused": int(np.sum(~a["ok"][~f].astype(bool))) if (~f).any() else 0,
            "refuse_p95_ms": _pct(a["ms"][~f], 95),
            "unsafe": int(np.sum(a["unsafe"])),
            "outcomes": {k: int(np.sum(a["reason"][f] == k)) for k in sorted(set(a["reason"][f].tolist()))},
            "refuse_reasons": {k: int(np.sum(a["reason"][~f] == k)) for k in sorted(set(a["reason"][~f].tolist()))},
        }
        if a["rest_ok"].size:
            out_cls[cls]["rest_success_rate"] = float(np.mean(a["rest_ok"]))
        all_ms += a["ms"].tolist()
        all_cpu += a["cpu"].tolist()
        all_ok += a["ok"][f].tolist()
    ms = np.asarray(all_ms)
    return {
        "p50_ms": _pct(ms, 50),
        "p95_ms": _pct(ms, 95),
        "success_rate": float(np.mean(all_ok)) if all_ok else float("nan"),
        "los_p50_us": float(np.percentile(np.asarray(los_times) * 1e6, 50)),
        "classes": out_cls,
        "_reasons": reasons,
        # CPU time of the planning thread: less sensitive than wall time to a shared, busy host.
        "_cpu_p50_ms": _pct(all_cpu, 50),
        "_cpu_p95_ms": _pct(all_cpu, 95),
        "_max_ms": float(ms.max()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lago bench planner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=40, help="scenes per class (default 40)")
    ap.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    ap.add_argument(
        "--classes", default=",".join(CLASSES), help=f"comma-separated scene classes (default all: {','.join(CLASSES)})"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    from lago.bench.deployed import add_config_args, config_source, describe, stack_from_args

    add_config_args(ap, "planner")
    args = ap.parse_args(argv)
    if args.scenes < 1:
        ap.error("--scenes must be >= 1")
    classes = tuple(c for c in args.classes.split(",") if c)
    if not classes or set(classes) - set(CLASSES):
        ap.error(f"--classes must name some of {', '.join(CLASSES)}")
    try:
        p, algo = deployed_params(stack_from_args(args))
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago bench planner: {exc}", file=sys.stderr)
        return 2
    if p.mode != "goal":
        print(
            f"note: the stack's planner runs mode {p.mode!r}; this bench times goal-directed planning "
            "(EGO) with its parameters",
            file=sys.stderr,
        )
    config = {
        "stack": config_source(args),
        "planner": describe(p),
        "scene": describe(algo.scene),
        "limits": describe(algo.limits),
    }
    r = run(args.scenes, args.seed, progress=not args.json, algo=algo, classes=classes)
    if args.json:
        print(
            json.dumps(
                {
                    **{k: r[k] for k in ("p50_ms", "p95_ms", "success_rate", "los_p50_us", "classes")},
                    "cpu_p50_ms": r["_cpu_p50_ms"],
                    "scenes": args.scenes,
                    "seed": args.seed,
                    "r_ee": algo.scene.r_ee,
                    "config": config,
                }
            )
        )
        return 0
    print(
        f"planner: r_ee {algo.scene.r_ee:g} m, s_m {algo.scene.s_m:g} m, grid {algo.scene.resolution:g} m, "
        f"v_max {algo.limits.v_max:g} m/s, a_max {algo.limits.a_max:g} m/s^2 (from {config['stack']})"
    )
    print(
        f"{'class':<12}{'scenes':>7}{'feasible':>9}{'success':>9}{'p50 ms':>9}{'p95 ms':>9}{'CPU p95':>9}"
        f"{'refused':>9}{'refuse p95':>11}{'unsafe':>7}"
    )
    for cls, c in r["classes"].items():
        print(
            f"{cls:<12}{c['scenes']:>7}{c['feasible']:>9}{c['success_rate']:>9.3f}{c['p50_ms']:>9.1f}"
            f"{c['p95_ms']:>9.1f}{c['cpu_p95_ms']:>9.1f}{c['refused']:>5}/{c['scenes'] - c['feasible']:<3}"
            f"{c['refuse_p95_ms']:>11.1f}{c['unsafe']:>7}"
        )
    for cls, c in r["classes"].items():
        extra = f"; from rest {c['rest_success_rate']:.3f}" if "rest_success_rate" in c else ""
        print(
            f"  {cls}: "
            + ", ".join(f"{k}={v}" for k, v in c["outcomes"].items())
            + (
                " | infeasible: " + ", ".join(f"{k}={v}" for k, v in c["refuse_reasons"].items())
                if c["refuse_reasons"]
                else ""
            )
            + extra
        )
    print(
        f"all: plan p50 {r['p50_ms']:.1f} ms, p95 {r['p95_ms']:.1f} ms, max {r['_max_ms']:.1f} ms; "
        f"CPU p50 {r['_cpu_p50_ms']:.1f} ms, p95 {r['_cpu_p95_ms']:.1f} ms; success {r['success_rate']:.3f}; "
        f"LOS p50 {r['los_p50_us']:.0f} us"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
