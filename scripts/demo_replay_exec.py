"""Replay recorded demonstrations through the executor's command path on the simulated arm.

Each demonstration's recorded actions become one committed plan (stepped clock), limited by
`CommandStream` with the stack's limits as the executor limits them, and executed on the MuJoCo
arm; the episode succeeds when the task's success test holds. Use it to check that a change to
the limits (a margin, a braking rate) leaves the demonstrations working:

    lago collect --task pick_place --episodes 3 --out /tmp/demo3/pick_place
    .venv/bin/python scripts/demo_replay_exec.py /tmp/demo3/pick_place --margin 0.006
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import zarr

from common.config import DEFAULT_LIMITS, DEFAULT_TIMING
from common.exec_command import CommandStream
from common.exec_config import ExecutorConfig
from common.exec_plan import CommittedPlan
from services.robot_sim.sim import SimRobot


def replay(data: str, cfg: ExecutorConfig, settle_steps: int = 20) -> list[tuple[int, bool]]:
    """(seed, success) per demonstration of ``data``
    (a clean collection: demonstration i was attempt i, seed ``attrs.seed + i``)."""
    z = zarr.open_group(data, mode="r")
    ends = z["meta"]["episode_ends"][:]
    if int(z.attrs.get("attempts", 0)) != len(ends):
        raise ValueError(f"{data}: some attempts were dropped, so demonstration seeds are unknown")
    act = z["data"]["action"][:]
    seed0 = int(z.attrs.get("seed", 0))
    R, h = cfg.ticks_per_step, 1.0 / cfg.control_hz
    sim = SimRobot(str(z.attrs["task"]), seed=seed0)
    out = []
    try:
        for i, (a, b) in enumerate(zip(np.r_[0, ends[:-1]], ends)):
            sim.reset(seed0 + i)
            rows = act[a:b]
            stream = CommandStream(cfg, {"starvation_events": 0, "starvation_ticks": 0})
            stream.start(stream.initial(sim.read_state().as_action()), 0.0)
            plan = CommittedPlan()
            plan.splice(0, list(range(len(rows))), rows, chunk=0)
            ok = False
            for n in range(1, (len(rows) + settle_steps) * R + 1):
                cmd, _, _ = stream.next(plan, n / R, n, n * h, h)
                sim.command(cmd)
                sim.advance()
                if sim.task.success():
                    ok = True
                    break
            out.append((seed0 + i, ok))
    finally:
        sim.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", help="clean `lago collect` datasets")
    ap.add_argument("--margin", type=float, default=None, help="limits.face_margin, m (default: the shipped one)")
    ap.add_argument("--a-face", type=float, default=None, help="limits.a_face, m/s^2 (default: the shipped one)")
    a = ap.parse_args(argv)
    upd = {k: v for k, v in (("face_margin", a.margin), ("a_face", a.a_face)) if v is not None}
    cfg = ExecutorConfig.from_stack(DEFAULT_TIMING, DEFAULT_LIMITS.model_copy(update=upd), mode="stepped")
    ok = tot = 0
    for d in a.data:
        for seed, succ in replay(d, cfg):
            tot += 1
            ok += succ
            print(f"{d} seed {seed}: {'success' if succ else 'FAIL'}")
    print(f"face_margin {cfg.face_margin}, a_face {cfg.a_face}: {ok}/{tot} succeed")
    return 0 if ok == tot else 1


if __name__ == "__main__":
    sys.exit(main())
