"""Planner benchmark: plan time and success on a fixed, seeded set of random obstacle scenes.

Each scene has a random start and goal in the arm's workspace and 1-3 obstacles placed across the
line between them. A plan counts as a success when, sampled finely and checked independently of
the planner's own check, it keeps r_ee + s_m clearance from every obstacle, stays within the
per-axis velocity/acceleration limits, starts at the start and ends within 1 cm of the goal.

The planner is the deployed one: scene geometry (r_ee, s_m, grid resolution, workspace), limits
and EGO parameters come from the stack file's ``services.planner.params`` through the function
the planner service uses (``services.planner.server.algorithm_params``); ``--config`` and
``--param planner.KEY=VALUE`` select others. The JSON output lists them under ``config``.

Usage: ``lago bench planner [--scenes 100] [--seed 0] [--config FILE] [--param planner.r_ee=0.05] [--json]``.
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
from services.planner.ego import Limits, plan

__all__ = ["make_scenes", "verify_plan", "run", "main"]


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


def verify_plan(res, scene: Scene, start: np.ndarray, goal: np.ndarray, limits: Limits, step: float = 0.002) -> dict:
    """Independent fine check of a plan result (see the module docstring)."""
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
    out["ok"] = bool(
        clear >= scene.params.clearance - 1e-9
        and out["vel_ratio"] <= 1.0 + 1e-3
        and out["acc_ratio"] <= 1.0 + 1e-3
        and out["end_err"] <= 0.01
        and start_err <= 1e-6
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


def run(n_scenes: int = 100, seed: int = 0, progress: bool = False, algo=None) -> dict:
    """Plan every scene; returns p50/p95 plan time (ms), success rate and the LOS check's p50 (us).

    ``algo``: a ``services.planner.server.PlannerAlgoParams`` (default: the deployed planner's).
    """
    if n_scenes < 1:
        raise ValueError(f"n_scenes must be >= 1, got {n_scenes}")
    if algo is None:
        algo = deployed_params()[1]
    problems = make_scenes(n_scenes, seed, algo.scene)
    limits = algo.limits
    eparams = algo.ego
    times, cpu_times, los_times, oks = [], [], [], []
    reasons: dict[str, int] = {}
    it = problems
    if progress:
        from tqdm import tqdm

        it = tqdm(problems, desc="planner bench", file=sys.stderr)
    for prob in it:
        scene = Scene(prob["obstacles"], algo.scene)  # built once per scene, as at the 1 Hz scene update
        for _ in range(5):
            t0 = time.perf_counter()
            scene.segment_collides(prob["start"], prob["goal"])
            los_times.append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        res = plan(prob["start"], prob["goal"], scene, limits=limits, params=eparams)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        ver = verify_plan(res, scene, prob["start"], prob["goal"], limits)
        oks.append(ver["ok"])
        key = "ok" if ver["ok"] else (res.reason if not res.success else "verify_failed")
        reasons[key] = reasons.get(key, 0) + 1
    ms = np.asarray(times) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "success_rate": float(np.mean(oks)),
        "los_p50_us": float(np.percentile(np.asarray(los_times) * 1e6, 50)),
        "_reasons": reasons,
        # CPU time of the planning thread: less sensitive than wall time to a shared, busy host.
        "_cpu_p50_ms": float(np.percentile(np.asarray(cpu_times) * 1e3, 50)),
        "_cpu_p95_ms": float(np.percentile(np.asarray(cpu_times) * 1e3, 95)),
        "_max_ms": float(ms.max()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lago bench planner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=100, help="number of random scenes (default 100)")
    ap.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    from lago.bench.deployed import add_config_args, config_source, describe, stack_from_args

    add_config_args(ap, "planner")
    args = ap.parse_args(argv)
    if args.scenes < 1:
        ap.error("--scenes must be >= 1")
    try:
        p, algo = deployed_params(stack_from_args(args))
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago bench planner: {exc}", file=sys.stderr)
        return 2
    if p.mode != "goal":
        print(f"note: the stack's planner runs mode {p.mode!r}; this bench times goal-directed planning "
              "(EGO) with its parameters", file=sys.stderr)
    config = {"stack": config_source(args), "planner": describe(p), "scene": describe(algo.scene),
              "limits": describe(algo.limits)}
    r = run(args.scenes, args.seed, progress=not args.json, algo=algo)
    if args.json:
        print(json.dumps({**{k: r[k] for k in ("p50_ms", "p95_ms", "success_rate", "los_p50_us")},
                          "cpu_p50_ms": r["_cpu_p50_ms"], "scenes": args.scenes, "seed": args.seed,
                          "r_ee": algo.scene.r_ee, "config": config}))
        return 0
    print(f"planner: r_ee {algo.scene.r_ee:g} m, s_m {algo.scene.s_m:g} m, grid {algo.scene.resolution:g} m, "
          f"v_max {algo.limits.v_max:g} m/s, a_max {algo.limits.a_max:g} m/s^2 (from {config['stack']})")
    print(f"{'metric':<16}{'value':>12}")
    print(f"{'plan p50 (ms)':<16}{r['p50_ms']:>12.2f}")
    print(f"{'plan p95 (ms)':<16}{r['p95_ms']:>12.2f}")
    print(f"{'plan max (ms)':<16}{r['_max_ms']:>12.2f}")
    print(f"{'cpu p50 (ms)':<16}{r['_cpu_p50_ms']:>12.2f}")
    print(f"{'cpu p95 (ms)':<16}{r['_cpu_p95_ms']:>12.2f}")
    print(f"{'success rate':<16}{r['success_rate']:>12.3f}")
    print(f"{'LOS p50 (us)':<16}{r['los_p50_us']:>12.1f}")
    print("outcomes: " + ", ".join(f"{k}={v}" for k, v in sorted(r["_reasons"].items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
