"""What each contact onset of a ``lago eval`` run happened in: the body, the TCP's and the
command's distance from the obstacles, how far the hand had turned since the arm's shape was
last published, and the source and trigger of the chunk that drove the tick.

    python scripts/contact_context.py runs/arm_eval/st_arm_base [more run dirs ...]

The turn: the largest change of the commanded yaw (the rot6d's first column) between the onset
and any tick since the start of the previous scene interval (the simulator publishes the scene
every 10 steps, 100 ticks, with a new arm shape when a part moved 2 cm), so it bounds how stale
the palm's offsets in the planner's scene could be. Reads the episode files only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from services.planner.collision import Scene, SceneParams

SCENE_TICKS = 100


def context(run_dir: Path, turned_deg: float) -> tuple[int, int]:
    n = turned = 0
    for f in sorted((run_dir / "episodes").glob("episode_*.json")):
        ep = json.loads(f.read_text())
        if not ep.get("contact_onsets"):
            continue
        z = np.load(f.with_suffix(".npz"), allow_pickle=True)
        scene = Scene(json.loads(str(z["obstacles"])), SceneParams(r_ee=0.08, s_m=0.0), build_grid=False)
        cmd, ee, chunk, rid = z["log_cmd"], z["log_ee_pos"], z["log_chunk"], z["b_request_id"]
        yaw = np.arctan2(cmd[:, 1], cmd[:, 0])
        for tick, body in ep["contact_onsets"]:
            t0 = max((tick // SCENE_TICKS - 1) * SCENE_TICKS, 0)
            dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (yaw[tick] - yaw[t0 : tick + 1]))))).max()
            k = np.flatnonzero(rid == chunk[tick])
            src = f"{z['b_source'][k[0]]} {z['b_trigger'][k[0]][:40]}" if k.size else "-"
            print(
                f"{run_dir.name} seed {ep['seed']} tick {tick} {body}: TCP {scene.signed_distance(ee[tick]):.3f} m,"
                f" command {scene.signed_distance(cmd[tick, :3]):.3f} m, turned {dyaw:.0f} deg; {src}"
            )
            n += 1
            turned += dyaw >= turned_deg
    return n, turned


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories written by lago eval")
    ap.add_argument("--turned-deg", type=float, default=15.0, help="the turn the summary counts")
    a = ap.parse_args()
    n = turned = 0
    for r in a.runs:
        dn, dt = context(r, a.turned_deg)
        n, turned = n + dn, turned + dt
    print(f"{turned} of {n} onsets with the hand turned {a.turned_deg:g} deg or more")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
