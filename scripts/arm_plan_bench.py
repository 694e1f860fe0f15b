"""What the whole-arm model costs the planner: the same problems planned with the hand sphere only
and with the simulator's arm parts (its home pose), side by side in one run.

    python scripts/arm_plan_bench.py [--problems 40] [--seed 0]

Problems are ``lago.bench.planner.make_scenes`` (start and goal at rest, 1-3 obstacles across
the line). Prints, per model: plans that succeed, plan time p50/p95 and scene build time
p50/p95 (the build includes the occupancy grid). A problem the hand alone can solve may have no
solution for the arm: its parts reach 0.47 m behind the TCP.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from lago.bench.planner import make_scenes
from services.planner.collision import Scene, SceneParams
from services.planner.ego import plan
from services.robot_sim.sim import SimRobot


def run(problems: int, seed: int) -> dict:
    arm = SimRobot("pick_place", seed=0).arm_parts()
    sp = SceneParams()
    probs = make_scenes(problems, seed=seed)
    out = {}
    for name, parts in (("hand", []), ("arm", arm)):
        plans, builds, ok = [], [], 0
        for p in probs:
            t0 = time.perf_counter()
            sc = Scene(p["obstacles"], sp, arm=parts)
            builds.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            ok += plan(p["start"], p["goal"], sc).success
            plans.append(time.perf_counter() - t0)
        out[name] = {
            "success": ok,
            "problems": len(probs),
            "spheres": len(sc.arm_offsets) - 1,
            "plan_p50_ms": 1e3 * float(np.median(plans)),
            "plan_p95_ms": 1e3 * float(np.percentile(plans, 95)),
            "build_p50_ms": 1e3 * float(np.median(builds)),
            "build_p95_ms": 1e3 * float(np.percentile(builds, 95)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    print(json.dumps(run(args.problems, args.seed), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
