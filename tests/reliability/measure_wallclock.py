"""Commanded speed against the wall clock, on the hardware-like servo arm, through the full stack.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m tests.reliability.measure_wallclock --duration 300 --busy 1

Runs the realtime stack (router, robot_sim with ``driver: servo``, inference, planner, refiner)
for ``--duration`` seconds of episodes, with ``--busy`` processes spinning on the CPU beside it,
then reports, from the driver's own arrival stamps and from the executor's episode logs: the
largest per-axis and norm speed of the commanded position between consecutive commands and over
20 ms windows, the smallest interval between commands, and the executor's stall counters.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np

from common.episode_log import EpisodeLog


def _spin(stop) -> None:  # a busy core
    x = 0
    while not stop.is_set():
        for _ in range(100000):
            x += 1


def _speeds(t: np.ndarray, p: np.ndarray, window: float) -> tuple[float, float]:
    """(max per-axis, max norm) speed of p over windows of at least ``window`` s (0: consecutive)."""
    if window <= 0:
        j = np.arange(1, len(t))
        i = j - 1
    else:
        i = np.arange(len(t))
        j = np.searchsorted(t, t + window)
        ok = j < len(t)
        i, j = i[ok], j[ok]
    dt = (t[j] - t[i])[:, None]
    d = (p[j] - p[i]) / dt
    return float(np.abs(d).max()), float(np.linalg.norm(d, axis=1).max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--busy", type=int, default=1, help="busy processes beside the stack")
    ap.add_argument("--out", help="write the figures here as JSON")
    args = ap.parse_args(argv)
    from common.execution import FLAG_LATE
    from tests.reliability.stack import Stack

    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    busy = [ctx.Process(target=_spin, args=(stop,), daemon=True) for _ in range(args.busy)]
    for b in busy:
        b.start()
    tmp = Path(tempfile.mkdtemp(prefix="lago_wallclock_"))
    rec = tmp / "driver_cmds.npz"
    try:
        with Stack(
            tmp,
            clock="realtime",
            episodes=0,
            seed=1000,
            name="wallclock",
            extra_params={
                "robot_sim": {
                    "driver": "servo",
                    "fault_file": str(tmp / "fault.json"),
                    "driver_params": {"time_limit_s": 20.0, "meas_noise_m": 0.001, "record_commands": str(rec)},
                }
            },
        ) as s:
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.duration:
                time.sleep(1.0)
            ends = [m for _, m in s.rec.episodes if m.event == "end"]
            s.stop(60)
    finally:
        stop.set()
        for b in busy:
            b.join(5)
    with np.load(rec) as z:
        t, cmd, resets = z["t"], z["cmd"], z["reset"]
    out = {
        "duration_s": float(t[-1] - t[0]),
        "commands": int(len(t)),
        "episodes_ended": len(ends),
        "outcomes": {o: sum(1 for e in ends if e.outcome == o) for o in {e.outcome for e in ends}},
    }
    # each episode starts at the start pose (a reset): measure within episodes
    cut = np.flatnonzero(np.diff(resets) != 0) + 1
    drv = {"consecutive": [0.0, 0.0], "20ms": [0.0, 0.0]}
    min_gap = np.inf
    for seg in np.split(np.arange(len(t)), cut):
        if len(seg) < 3:
            continue
        ts, ps = t[seg], cmd[seg, 0:3]
        min_gap = min(min_gap, float(np.diff(ts).min()))
        for key, w in (("consecutive", 0.0), ("20ms", 0.02)):
            a, n = _speeds(ts, ps, w)
            drv[key] = [max(drv[key][0], a), max(drv[key][1], n)]
    out["driver_stamps"] = {
        "max_axis_speed_consecutive": drv["consecutive"][0],
        "max_norm_speed_consecutive": drv["consecutive"][1],
        "max_axis_speed_20ms": drv["20ms"][0],
        "max_norm_speed_20ms": drv["20ms"][1],
        "min_interval_ms": min_gap * 1e3,
    }
    # late_ticks: ticks flagged late (after a stall or > 1 period late); skipped: tick indices never run
    ex = {"max_axis_speed": 0.0, "max_norm_speed": 0.0, "late_ticks": 0, "skipped_ticks": 0, "max_interval_ms": 0.0}
    for f in sorted((tmp / "wallclock" / "episodes").glob("episode_*.npz")):
        log = EpisodeLog.load(f)
        lt, lc, tau, flags = log.t, log.cmd, log.tau, log.flags
        if len(lt) < 3:
            continue
        ticks = np.round(tau * 10).astype(int)
        ex["skipped_ticks"] += int(np.sum(np.diff(ticks) - 1))
        ex["late_ticks"] += int(np.sum((flags & FLAG_LATE) != 0))
        a, n = _speeds(lt, lc[:, 0:3], 0.0)
        ex["max_axis_speed"] = max(ex["max_axis_speed"], a)
        ex["max_norm_speed"] = max(ex["max_norm_speed"], n)
        ex["max_interval_ms"] = max(ex["max_interval_ms"], float(np.diff(lt).max()) * 1e3)
    out["executor_logs"] = ex
    out["v_max"] = 0.6
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
