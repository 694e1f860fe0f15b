"""``lago soak``: run the full stack in realtime for a while and report what drifts.

The stack is the evaluation stack (router, robot_sim, inference, planner, refiner as separate
processes on a free loopback port, episodes back to back). Every few seconds the resident set
size of each process is read from ``/proc/<pid>/status`` (``VmRSS``). At the end it reports, per
service, RSS at start and end and its growth; starvation events and ticks; the control loop's
period error (p50/p99 of the measured tick-to-tick interval minus the control period, from the
per-episode logs); restarts; and it writes a JSON report and a plot of RSS over time.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

log = logging.getLogger("lago.soak")
ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("router", "robot_sim", "inference", "planner", "refiner")


def rss_mb(pid: int | None) -> float | None:
    """Resident set size of a process in MB (``VmRSS``), or None if it is gone."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (FileNotFoundError, ProcessLookupError, ValueError):
        return None
    return None


def period_errors(ep_dir: Path, period_s: float) -> np.ndarray:
    """Tick-to-tick interval minus the control period (s), over every logged realtime episode."""
    from lago.eval.metrics import load_run

    out = []
    for log, _ in load_run(ep_dir):
        t = np.asarray(() if log.t is None else log.t, dtype=np.float64)
        n = np.asarray(() if log.tau is None else log.tau, dtype=np.float64)
        if t.size < 2:
            continue
        dn = np.diff(n) * round(1.0 / (np.median(np.diff(n)) or 1.0))  # ticks between entries (skips > 1)
        dt = np.diff(t)
        out.append(dt / np.maximum(dn, 1.0) - period_s)
    return np.concatenate(out) if out else np.zeros(0)


def starvation(ep_dir: Path) -> tuple[int, int, int]:
    """(episodes, starvation events, starvation ticks) over the logged episodes."""
    from common.execution import FLAG_STARVING
    from lago.eval.metrics import load_run

    events = ticks = 0
    eps = load_run(ep_dir)
    for log, summary in eps:
        events += int(summary.get("starvation", 0))
        if log.flags is not None:
            ticks += int(np.count_nonzero(np.asarray(log.flags) & FLAG_STARVING))
    return len(eps), events, ticks


def plot(samples: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    t = np.array([s["t_s"] for s in samples])
    for name in SERVICES:
        y = np.array([np.nan if s["rss_mb"].get(name) is None else s["rss_mb"][name] for s in samples], dtype=float)
        ax.plot(t, y, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RSS (MB)")
    ax.set_title("lago soak: resident memory per process")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_soak(
    minutes: float, interval_s: float, out_json: Path, out_png: Path, checkpoint: str | None, progress: bool = True
) -> dict:
    from tqdm import tqdm

    from common.config import load_config
    from lago.eval.run import DEFAULT_CHECKPOINT, EvalSpec, free_port, stack_config
    from lago.launcher import Launcher, stack_commands

    work = Path(tempfile.mkdtemp(prefix="lago_soak_"))
    ep_dir = work / "episodes"
    spec = EvalSpec(checkpoint=str(checkpoint or DEFAULT_CHECKPOINT), clock="realtime", episodes=0, device="cpu")
    cfg_dict = stack_config(spec, free_port(), ep_dir)
    cfg_path = work / "stack.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg_dict, sort_keys=False))
    cfg = load_config(cfg_path)
    samples: list[dict] = []
    duration = minutes * 60.0
    with open(work / "stack.log", "w") as out:
        launcher = Launcher(
            stack_commands(cfg, str(cfg_path)), router_listen=cfg.router.listen, out=out, exit_with="robot_sim"
        )
        with launcher.background() as th:
            t0 = time.monotonic()
            bar = tqdm(total=int(duration), unit="s", desc="soak", file=sys.stderr, disable=not progress)
            shown = 0
            while th.is_alive() and not launcher.interrupted.is_set():
                now = time.monotonic() - t0
                samples.append(
                    {
                        "t_s": round(now, 2),
                        "rss_mb": {c.spec.name: rss_mb(c.pid if c.alive() else None) for c in launcher.children},
                        "pids": {c.spec.name: c.pid for c in launcher.children},
                    }
                )
                if now >= duration:
                    break
                step = min(interval_s, duration - now)
                th.join(step)
                new = min(int(time.monotonic() - t0), int(duration))
                bar.update(new - shown)
                shown = new
            bar.close()
            restarts = {c.spec.name: c.restarts for c in launcher.children}
            # a clean stop of robot_sim first: it writes the log of the episode it is in
            rs = launcher.child("robot_sim")
            import signal

            rs.signal(signal.SIGTERM)
            deadline = time.monotonic() + 30
            while rs.alive() and time.monotonic() < deadline:
                time.sleep(0.1)
    wall = samples[-1]["t_s"] if samples else 0.0
    per = {}
    for name in SERVICES:
        vals = [(s["t_s"], s["rss_mb"].get(name)) for s in samples if s["rss_mb"].get(name) is not None]
        if not vals:
            continue
        # start = the first sample after the service is fully up (inference loads its model)
        warm = [v for t, v in vals if t >= min(30.0, wall / 4)] or [v for _, v in vals]
        per[name] = {
            "rss_start_mb": round(warm[0], 1),
            "rss_end_mb": round(vals[-1][1], 1),
            "growth_mb": round(vals[-1][1] - warm[0], 1),
            "rss_max_mb": round(max(v for _, v in vals), 1),
            "restarts": restarts.get(name, 0),
        }
    n_eps, events, ticks = starvation(ep_dir) if ep_dir.exists() else (0, 0, 0)
    err = period_errors(ep_dir, 1.0 / cfg.timing.control_hz) if ep_dir.exists() else np.zeros(0)
    report = {
        "minutes": minutes,
        "wall_s": wall,
        "sample_interval_s": interval_s,
        "episodes": n_eps,
        "services": per,
        "starvation_events": events,
        "starvation_ticks": ticks,
        "period_error_ms": {
            "n": int(err.size),
            "p50": None if not err.size else round(float(np.percentile(err, 50)) * 1e3, 3),
            "p99": None if not err.size else round(float(np.percentile(err, 99)) * 1e3, 3),
            "max": None if not err.size else round(float(err.max()) * 1e3, 3),
        },
        "samples": samples,
        "stack_dir": str(work),
    }
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(report, indent=1))
    try:
        plot(samples, out_png)
    except Exception as exc:  # the plot is a convenience: the JSON holds the same numbers
        log.warning("plot not written: %s", exc)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lago soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="how long to run the stack (default 10)")
    p.add_argument("--interval", type=float, default=5.0, help="seconds between RSS samples (default 5)")
    p.add_argument("--checkpoint", help="policy checkpoint (default: the shipped one)")
    p.add_argument("--out", default=str(ROOT / "reports" / "reliability_soak.json"), help="JSON report path")
    p.add_argument("--plot", default=str(ROOT / "reports" / "reliability_soak.png"), help="RSS plot path")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = p.parse_args(argv)
    if not args.minutes > 0 or not args.interval > 0:
        print("lago soak: --minutes and --interval must be > 0", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    rep = run_soak(args.minutes, args.interval, Path(args.out), Path(args.plot), args.checkpoint)
    summary = {k: v for k, v in rep.items() if k != "samples"}
    if args.json:
        print(json.dumps(summary))
    else:
        for name, s in rep["services"].items():
            print(
                f"{name:>10}: RSS {s['rss_start_mb']:.1f} -> {s['rss_end_mb']:.1f} MB ({s['growth_mb']:+.1f}), "
                f"restarts {s['restarts']}"
            )
        pe = rep["period_error_ms"]
        print(
            f"episodes {rep['episodes']}, starvation {rep['starvation_events']} events / {rep['starvation_ticks']} ticks, "
            f"period error p50 {pe['p50']} ms p99 {pe['p99']} ms"
        )
        print(f"report: {args.out}, plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
