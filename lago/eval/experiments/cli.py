"""``lago study``: train what the paper's studies need and run them, with cached results.

    lago study train [--tasks ...] [--variants ...] [--demos scripted|keyboard] [--steps N] [--device D]
    lago study q1|q2|q3|long|all [--episodes N] [--delay d] [--tasks ...] [--rerun] [--report-only]

``train`` collects each task's demonstrations once (``data/<task>``), trains each variant in
``runs/train/study/<name>`` (resumable: a rerun continues, a finished run is skipped) and exports
the weights to ``checkpoints/studies/<name>``, which the studies use in preference to a
shipped ``checkpoints/<name>`` (so every compared variant has the same budget). Every study point is one ``lago eval``
cached under ``runs/studies/<study>/``; reports go to ``reports/studies/``. On a GPU host,
``lago study train --device cuda`` then ``lago study all`` reruns everything.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Sequence

from lago.eval.experiments.studies import POINTS, REPORTS, STUDIES, TASKS, StudySettings, run_points, write_report
from lago.eval.run import ROOT

VARIANTS = ("dp", "sail", "cfg", "la_cfg")
#: what each study needs trained: (tasks, variants, demos)
NEEDS = {
    "q1": (None, ("sail", "cfg", "la_cfg"), "scripted"),
    "q2": (TASKS, ("dp", "la_cfg"), "scripted"),
    "q3": (TASKS, ("la_cfg",), "scripted"),
    "long": (("pick_place",), ("la_cfg",), "keyboard"),
}


def _names(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def _machine() -> str:
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    except Exception:  # torch missing or a broken CUDA install: the machine line is informative only
        gpu = "unknown"
    return f"{platform.node()}: {os.cpu_count()} CPU cores, {gpu}"


def reproducing_command(argv: Sequence[str]) -> str:
    """The ``lago study`` command a report names: without ``--report-only`` and ``--rerun``, which
    choose which points run now, not what they are (each point's own command is in the report)."""
    return "lago study " + " ".join(shlex.quote(x) for x in argv if x not in ("--report-only", "--rerun"))


def train_all(
    tasks: Sequence[str],
    variants: Sequence[str],
    demos: str,
    steps: int,
    lr: float,
    batch: int,
    device: str,
    threads: int | None,
    n_demos: int,
    checkpoints: Path,
) -> list[dict]:
    """Collect and train what is missing; returns one timing record per dataset and per run."""
    from services.inference.export import export_checkpoint
    from services.inference.train import TrainConfig, latest_checkpoint, train
    from services.robot_sim.collect import collect

    if threads:
        import torch

        torch.set_num_threads(threads)
    records = []
    for task in tasks:
        suffix = "" if demos == "scripted" else f"_{demos}"
        data = ROOT / "data" / f"{task}{suffix}"
        if not (data / "zarr.json").exists() and not (data / ".zgroup").exists():
            print(f"collect {task} ({demos}, {n_demos} episodes) -> {data.relative_to(ROOT)}", file=sys.stderr)
            t0 = time.monotonic()
            res = collect(task, n_demos, data, expert=demos, force=data.exists())
            records.append(
                {
                    "job": f"collect {task}{suffix}",
                    "wall_s": time.monotonic() - t0,
                    "episodes": res["episodes"],
                    "steps": res["steps"],
                }
            )
        for v in variants:
            name = f"{task}{suffix}_{v}"
            out = ROOT / "runs" / "train" / "study" / name
            before = latest_checkpoint(out)
            start = int(json.loads((before / "config.json").read_text()).get("step", 0)) if before else 0
            cfg = TrainConfig(
                task=task,
                variant=v,
                data=str(data),
                out=str(out),
                steps=steps,
                batch=batch,
                lr=lr,
                device=device,
                resume=True,
            )
            if start < steps:
                print(f"train {name}: steps {start}..{steps} on {device}", file=sys.stderr)
            t0 = time.monotonic()
            ck = train(cfg)
            wall = time.monotonic() - t0
            if start < steps:
                records.append(
                    {
                        "job": f"train {name}",
                        "steps": steps - start,
                        "wall_s": wall,
                        "steps_per_s": (steps - start) / max(wall, 1e-9),
                        "device": device,
                        "batch": batch,
                    }
                )
            dest = checkpoints / "studies" / name
            export_checkpoint(ck, dest)
            print(f"  exported {ck.relative_to(ROOT)} -> {dest.relative_to(ROOT)}", file=sys.stderr)
    return records


def _log_training(records: list[dict], command: str) -> None:
    if not records:
        return
    REPORTS.mkdir(parents=True, exist_ok=True)
    path = REPORTS / "training.json"
    log = json.loads(path.read_text()) if path.exists() else []
    log.append({"command": command, "machine": _machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "jobs": records})
    path.write_text(json.dumps(log, indent=1))


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[2:] if argv is None else argv)
    p = argparse.ArgumentParser(
        prog="lago study",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("what", choices=[*STUDIES, "all", "train"], help="a study, all four, or train their checkpoints")
    p.add_argument(
        "--episodes", type=int, default=StudySettings.episodes, help="rollouts per point (default %(default)s)"
    )
    p.add_argument(
        "--delay", type=int, default=StudySettings.delay, help="stepped-clock δ of every point (default %(default)s)"
    )
    p.add_argument("--seed", type=int, default=StudySettings.seed)
    p.add_argument("--tasks", type=_names, default=TASKS, help="comma-separated tasks (default: all four)")
    p.add_argument("--q1-task", default=StudySettings.q1_task, help="task of the shift study (default %(default)s)")
    p.add_argument("--checkpoints", default=str(ROOT / "checkpoints"), help="checkpoint root (default checkpoints/)")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="use PATH for checkpoint NAME (e.g. pick_place_la_cfg=checkpoints/pick_place_la_cfg_dart); repeatable",
    )
    p.add_argument("--device", default="auto", help="inference (and, for train, training) device")
    p.add_argument("--rerun", action="store_true", help="ignore cached points")
    p.add_argument("--report-only", action="store_true", help="write the reports from cached points only")
    # train
    p.add_argument("--variants", type=_names, default=None, help="train: variants (default: what the studies need)")
    p.add_argument("--demos", choices=["scripted", "keyboard"], default=None, help="train: demonstration style")
    p.add_argument("--steps", type=int, default=12000, help="train: gradient steps per variant (default 12000)")
    p.add_argument("--lr", type=float, default=5e-4, help="train: learning rate (default 5e-4)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--threads", type=int, default=None, help="train: torch CPU threads")
    p.add_argument("--demo-episodes", type=int, default=200, help="train: demonstrations per task (default 200)")
    a = p.parse_args(argv)
    bad = [t for t in a.tasks if t not in TASKS]
    if bad:
        p.error(f"unknown task(s) {bad}; choose from {list(TASKS)}")
    command = "lago study " + " ".join(shlex.quote(x) for x in argv)
    report_command = reproducing_command(argv)
    ckroot = Path(a.checkpoints).resolve()
    overrides = {}
    for item in a.checkpoint:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            p.error(f"--checkpoint expects NAME=PATH, got {item!r}")
        from services.inference.policy import resolve_checkpoint

        try:  # a checkpoint directory, or a run directory whose latest.json names one
            overrides[name] = str(resolve_checkpoint(path).resolve())
        except ValueError as exc:
            p.error(f"--checkpoint {name}: {exc}")
    if a.what == "train":
        jobs = []
        if a.variants or a.demos:
            jobs.append((a.tasks, a.variants or VARIANTS, a.demos or "scripted"))
        else:
            for study, (tasks, variants, demos) in NEEDS.items():
                jobs.append((tasks or (a.q1_task,), variants, demos))
        records: list[dict] = []
        try:
            for tasks, variants, demos in jobs:
                tasks = [t for t in tasks if t in a.tasks or tasks == (a.q1_task,)]
                records += train_all(
                    tasks, variants, demos, a.steps, a.lr, a.batch, a.device, a.threads, a.demo_episodes, ckroot
                )
        finally:
            _log_training(records, command)
        return 0
    settings = StudySettings(
        episodes=a.episodes,
        delay=a.delay,
        seed=a.seed,
        device=a.device,
        checkpoints=ckroot,
        q1_task=a.q1_task,
        tasks=a.tasks,
        overrides=overrides,
    )
    for study in STUDIES if a.what == "all" else (a.what,):
        points = POINTS[study](settings)
        if a.report_only:
            run_points(points, rerun=False, progress=lambda m: None, cached_only=True)
        else:
            run_points(points, rerun=a.rerun, progress=lambda m: print(m, file=sys.stderr))
        path = write_report(study, points, report_command)
        print(f"{study}: {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
