"""Where a ``lago eval`` run's answers spent their time, and what preceded each starvation.

    python scripts/realtime_breakdown.py runs/rt_budget50c [runs/st_budget50 ...]

Per run: SR, starvation events, ISJ mean and median per episode, the share of ticks the
acceleration bound cut, the chunks whose plan hit the planner's wall-clock cap, and the answer
latency (arrival minus observation step) with its inference / plan / refine parts and what
followed the plan (refining and transport); how often an answer took more steps than the T_d
estimated before it (the executor's own ``DelayEstimate``), and than T_d + 1; then, for each
episode that starved, the chunks of the 25 steps before it. Reads the episode logs only
(``common.episode_log``); the figures of reports/reliability.md's realtime sections come from it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.config import DEFAULT_TIMING
from common.episode_log import EpisodeLog
from common.exec_config import ExecutorConfig
from common.exec_intake import arrival_step
from common.exec_requests import DelayEstimate
from common.execution import FLAG_CLAMP_ACC, FLAG_STARVING

STEP_MS = DEFAULT_TIMING.dt * 1e3  # the runs use the default action period


def _pct(a) -> str:
    return "p50 %.0f p90 %.0f p99 %.0f max %.0f" % tuple(np.nanpercentile(a, [50, 90, 99, 100]))


def breakdown(run_dir: Path) -> None:
    summary = json.loads((run_dir / "summary.json").read_text())
    eps = summary["episodes"]
    isj = np.array([e["isj"] for e in eps])
    ok = sum(bool(e["success"]) for e in eps)
    starved = sum(e.get("starvation", 0) for e in eps)
    print(
        f"{run_dir}: SR {ok}/{len(eps)}, starvation {starved:.0f}, ISJ mean {isj.mean():.3g} median {np.median(isj):.3g}"
    )
    chunks = cut = clamped = ticks = 0
    lat, parts, starving, deltas = [], [], [], []
    over = [0, 0, 0]  # answers slower than the T_d before them, than T_d + 1; answers counted
    for f in sorted((run_dir / "episodes").glob("episode_*.npz")):
        log = EpisodeLog.load(f)
        chunks += log.n_boundaries
        cut += sum("plan_wall" in t for t in log.trigger)
        clamped += int(np.count_nonzero(log.flags & FLAG_CLAMP_ACC))
        ticks += log.n_commands
        deltas += list(log.delta[log.accepted])
        if log.latency_ms is not None:
            lat += list((log.arrival - log.obs_step) * STEP_MS)
            parts.append(log.latency_ms)
            est = DelayEstimate(ExecutorConfig())
            for k, (arr, obs) in enumerate(zip(log.arrival, log.obs_step)):
                d = arrival_step(float(arr)) - int(obs)
                if k >= 5:  # past the episode's first answers, which start the estimate
                    over[0] += d > est.t_d
                    over[1] += d > est.t_d + 1
                    over[2] += 1
                est.add(d)
        s = np.flatnonzero(log.flags & FLAG_STARVING)
        if s.size:
            starving.append((f.stem, log, int(log.step[s[0]]), int(s.size)))
    print(
        f"  chunks {chunks}, plans cut by the wall-clock cap {cut}, ticks on the acceleration bound {100 * clamped / max(ticks, 1):.1f} %"
    )
    if lat:
        p = np.concatenate(parts)
        print(f"  answer latency ms: {_pct(np.array(lat))}")
        for j, name in enumerate(("inference", "plan", "refine")):
            print(f"    {name:<9} {_pct(p[:, j])}")
        print(f"    after the plan (refine, transport) {_pct(np.array(lat) - p[:, 0] - p[:, 1])}")
        print(f"  delay δ of accepted chunks, steps: {_pct(np.array(deltas, dtype=float))}")
        print(
            f"  answers slower than the T_d before them {100 * over[0] / max(over[2], 1):.1f} %,"
            f" than T_d + 1 {100 * over[1] / max(over[2], 1):.1f} % (of {over[2]})"
        )
    for name, log, step, n in starving:
        print(f"  {name}: starving {n} ticks from step {step}; the chunks before it (obs, effect, δ, arrival, ms):")
        for i in np.flatnonzero((log.obs_step >= step - 25) & (log.obs_step <= step + 3)):
            ms = "" if log.latency_ms is None else " ".join(f"{x:.0f}" for x in log.latency_ms[i])
            print(
                f"    {log.obs_step[i]} {log.effect[i]} {log.delta[i]} {'-' if log.arrival is None else f'{log.arrival[i]:.2f}'} [{ms}] {log.source[i]} {log.trigger[i][:40]}"
            )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories written by lago eval")
    for r in ap.parse_args().runs:
        breakdown(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
