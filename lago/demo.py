"""``lago demo``: the main job.

The full LAGO stack (router, robot_sim with the executor, inference, planner, refiner as separate
processes, realtime clock) runs ``pick_place`` with unseen obstacles using the shipped
checkpoint, shows a live status line, and ends with the metrics table, a video and plots under
``runs/demo/``. ``--transport`` runs the small two-process transport demo instead.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Sequence

from common.config import load_config
from common.messages import Telemetry
from common.service import setup_logging
from lago.launcher import Launcher, open_probe, stack_commands

log = logging.getLogger("lago.demo")
ROOT = Path(__file__).resolve().parent.parent
TRANSPORT_DEMO = ROOT / "config" / "transport_demo.yaml"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lago demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=3, help="episodes of the full demo (default 3)")
    p.add_argument("--task", default="pick_place")
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoints/pick_place_la_cfg")
    p.add_argument("--clock", choices=["realtime", "stepped"], default="realtime")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--transport", action="store_true", help="run the two-process transport demo instead")
    p.add_argument("--stack", default=str(TRANSPORT_DEMO), help="transport demo: stack config")
    p.add_argument("--duration", type=float, default=8.0, help="transport demo: seconds to run (default 8)")
    args = p.parse_args(argv)
    if not args.transport:
        return full_demo(args)
    return transport_demo(args)


def full_demo(args: argparse.Namespace) -> int:
    from lago.eval.report import print_table
    from lago.eval.run import DEFAULT_CHECKPOINT, EvalSpec, run_eval

    run_dir = ROOT / "runs" / "demo"
    run_dir.mkdir(parents=True, exist_ok=True)
    spec = EvalSpec(
        task=args.task,
        checkpoint=args.checkpoint or str(DEFAULT_CHECKPOINT),
        planner="goal",
        refiner="on",
        clock=args.clock,
        episodes=args.episodes,
        seed=2000,
        obstacles=True,
        name="demo",
        record=None if args.no_video else str(run_dir / "demo.mp4"),
    )
    print(
        f"LAGO demo: {spec.task} with unseen obstacles, {spec.episodes} episodes, {spec.clock} clock, "
        f"checkpoint {Path(spec.checkpoint).name}; stack output in runs/demo/stack.log",
        flush=True,
    )
    try:
        agg, _, out = run_eval(spec, ROOT / "runs", live=True, command="lago demo")
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"lago demo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nlago demo: interrupted; the stack was stopped", file=sys.stderr)
        return 130
    print_table(agg)
    for line in report_lines(out, spec.record, spec.episodes):
        print(line)
    return 0


def video_paths(record: str | Path | None, episodes: int) -> list[Path]:
    """The videos robot_sim writes for ``record`` (its ``EpisodeRunner.write_video`` rule): the path itself
    for a one-episode run, else ``<stem>_000<suffix>``, ``<stem>_001<suffix>``, ... per episode."""
    if not record:
        return []
    path = Path(record)
    if episodes == 1:
        return [path]
    return [path.with_name(f"{path.stem}_{ep:03d}{path.suffix}") for ep in range(episodes)]


def _shown(path: Path) -> str:
    """``path`` relative to the working directory when it lies below it (as ``make demo`` runs)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def report_lines(run_dir: Path, record: str | Path | None, episodes: int) -> list[str]:
    """What the demo prints after the table: the files of the run that exist, and what is missing."""
    run_dir = Path(run_dir)
    lines = []
    summary = run_dir / "summary.md"
    lines.append(
        f"summary: {_shown(summary)}"
        if summary.exists()
        else f"summary: not written (see {_shown(run_dir / 'stack.log')})"
    )
    plots = sorted(run_dir.glob("*.png"))
    if plots:
        lines.append("plots: " + ", ".join(_shown(q) for q in plots))
    if not record:
        lines.append("video: off")
        return lines
    videos = video_paths(record, episodes)
    there = [v for v in videos if v.exists()]
    if there:
        lines.append("video: " + ", ".join(_shown(v) for v in there))
    if len(there) < len(videos):
        lines.append(
            f"video: {len(videos) - len(there)} of {len(videos)} not written (see {_shown(run_dir / 'stack.log')})"
        )
    return lines


def transport_demo(args: argparse.Namespace) -> int:
    setup_logging("demo")
    cfg = load_config(args.stack)
    launcher = Launcher(stack_commands(cfg, args.stack), router_listen=cfg.router.listen)
    tele: dict[str, Telemetry] = {}

    probe = None
    with launcher.background(args.duration) as th:
        try:
            time.sleep(0.5)
            probe = open_probe(cfg, "demo_probe", launcher)
            for name in cfg.services if probe is not None else ():
                # a dict assignment is atomic under the GIL: safe from Zenoh's callback thread
                probe.subscribe(Telemetry, lambda m: tele.__setitem__(m.service, m), topic=f"telemetry/{name}")
            th.join()
        finally:
            if probe is not None:
                probe.close()
    print("\nservice         uptime   rx     tx     rejected  latency p50 (ms)")
    for name in cfg.services:
        t = tele.get(name)
        if t is None:
            print(f"{name:<15} no telemetry received")
            continue
        rx = sum(v for k, v in t.counters.items() if k.startswith("rx/"))
        tx = sum(v for k, v in t.counters.items() if k.startswith("tx/") and not k.startswith("tx/telemetry"))
        rej = sum(v for k, v in t.counters.items() if k.startswith("rejected/"))
        lat = ", ".join(f"{k} {v.p50_ms:.2f}" for k, v in t.latency.items()) or "-"
        print(f"{name:<15} {t.uptime_s:5.1f}s  {rx:<6} {tx:<6} {rej:<9} {lat}")
    ok = all(name in tele for name in cfg.services)
    return 0 if ok else 1
