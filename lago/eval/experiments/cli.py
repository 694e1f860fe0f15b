"""``lago study``: train what the paper's studies need and run them, with cached results.

    lago study train [--tasks ...] [--variants ...] [--demos scripted|keyboard] [--jobs N] [--device D]
    lago study q1|q2|q3|long|all [--episodes N] [--delay d] [--tasks ...] [--rerun] [--report-only]

``train`` collects each task's demonstrations once and trains each variant, both by the task's
recipe (``lago.eval.experiments.recipes``: the best measured on this machine, the same for every
variant of a task), in ``runs/train/study/<name>`` (resumable: a rerun continues, a finished run
is skipped), and exports the weights to ``checkpoints/studies/<name>``, which the studies use in
preference to a shipped ``checkpoints/<name>``. ``--jobs N`` runs N collections or trainings at
once. Every study point is one ``lago eval`` cached under ``runs/studies/<study>/``; reports go
to ``reports/studies/``. On a GPU host, ``lago study train --device cuda --jobs 11`` then
``lago study all`` reruns everything.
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

from lago.eval.experiments.recipes import Recipe, recipe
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


def _dataset_episodes(path: Path) -> tuple[dict, int] | None:
    """A finished dataset's attributes and episode count, or None when there is none."""
    import zarr

    if not (path / "zarr.json").exists() and not (path / ".zgroup").exists():
        return None
    g = zarr.open_group(str(path), mode="r")
    return dict(g.attrs), int(g["meta/episode_ends"].shape[0])


def _collect_job(task: str, demos: str, rec: Recipe, data: str, progress: bool) -> dict:
    from services.robot_sim.collect import collect

    t0 = time.monotonic()
    res = collect(
        task,
        rec.episodes,
        data,
        expert=demos,
        seed=rec.seed,
        perturb=rec.perturb,
        force=Path(data).exists(),
        progress=progress,
    )
    name = Path(data).name
    return {
        "job": f"collect {name}",
        "wall_s": time.monotonic() - t0,
        "episodes": res["episodes"],
        "steps": res["steps"],
    }


def _train_job(cfg, threads: int | None) -> tuple[str, float]:
    import torch

    from services.inference.train import train

    if threads:
        torch.set_num_threads(threads)
    t0 = time.monotonic()
    ck = train(cfg)
    return str(ck), time.monotonic() - t0


def _run_step(start: int, out: Path) -> int:
    """The last logged step of a training run; ``start`` (where it resumes) until one is logged."""
    try:
        lines = (out / "log.jsonl").read_text().splitlines()
        return int(json.loads(lines[-1])["step"]) if lines else start
    except (OSError, ValueError, KeyError, IndexError):  # not started yet, or a line half written
        return start


def _run_jobs(fn, jobs: list[tuple], n_workers: int, label, watch=None) -> list:
    """``fn(*args)`` for every job: inline when ``n_workers`` is 1 (with each job's own progress
    bar), otherwise in that many spawned processes (training holds no Zenoh session, but spawn
    keeps torch and MuJoCo state out of the children), printing a status line every 30 s."""
    if n_workers <= 1 or len(jobs) <= 1:
        return [fn(*args) for args in jobs]
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    results: list = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(fn, *args): i for i, args in enumerate(jobs)}
        pending = set(futs)
        t0 = time.monotonic()
        try:
            while pending:
                done, pending = wait(pending, timeout=30, return_when=FIRST_COMPLETED)
                for f in done:
                    results[futs[f]] = f.result()
                    print(f"  done: {label(futs[f])} ({time.monotonic() - t0:.0f} s)", file=sys.stderr)
                if pending and watch is not None:
                    line = "; ".join(watch(futs[f]) for f in sorted(pending, key=futs.get))
                    print(f"  [{time.monotonic() - t0:.0f} s] {line}", file=sys.stderr)
        except BaseException:
            # queued jobs are dropped; running ones finish their run (they checkpoint, and a
            # rerun resumes them) before the error is raised
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return results


def train_all(
    wanted: Sequence[tuple[str, str, str]],
    overrides: dict,
    device: str,
    threads: int | None,
    checkpoints: Path,
    workers: int = 1,
    fp16: bool = False,
    root: Path = ROOT,
) -> list[dict]:
    """Collect and train what is missing for each ``(task, variant, demos)``, each task by its
    recipe (``overrides`` replace recipe fields for every task): data under ``root/data``, runs
    under ``root/runs/train/study``; returns one timing record per dataset and per run."""
    from services.inference.export import export_checkpoint
    from services.inference.train import TrainConfig, latest_checkpoint

    recs = {t: recipe(t).with_overrides(**overrides) for t, _, _ in wanted}
    records: list[dict] = []
    collections = []
    for task, demos in dict.fromkeys((t, d) for t, _, d in wanted):
        rec = recs[task]
        data = rec.data_dir(root, demos)
        found = _dataset_episodes(data)
        if found is None:
            collections.append((task, demos, rec, str(data), workers <= 1))
            continue
        bad = rec.data_mismatch(found[0], found[1], demos)
        if bad:
            raise ValueError(
                f"{data.relative_to(root)} holds other demonstrations than {task}'s recipe: {', '.join(bad)}; "
                "move it away to collect the recipe's"
            )
    for c in collections:
        print(f"collect {c[0]} ({c[1]}, {c[2].episodes} episodes) -> {Path(c[3]).relative_to(root)}", file=sys.stderr)
    records += _run_jobs(_collect_job, collections, workers, lambda i: f"collect {collections[i][0]}")

    runs = []
    for task, v, demos in wanted:
        rec = recs[task]
        name = f"{task}{'' if demos == 'scripted' else '_' + demos}_{v}"
        out = root / "runs" / "train" / "study" / name
        before = latest_checkpoint(out)
        start = int(json.loads((before / "config.json").read_text()).get("step", 0)) if before else 0
        cfg = TrainConfig(
            task=task,
            variant=v,
            data=str(rec.data_dir(root, demos)),
            out=str(out),
            steps=rec.steps,
            batch=rec.batch,
            lr=rec.lr,
            norm=rec.norm,
            obs_features=rec.obs_features,
            action_frame=rec.action_frame,
            device=device,
            resume=True,
            progress=workers <= 1,
        )
        if start < rec.steps:
            print(f"train {name}: steps {start}..{rec.steps} on {device}", file=sys.stderr)
        runs.append((name, out, start, cfg))

    def watch(i: int) -> str:
        name, out, start, cfg = runs[i]
        return f"{name} {_run_step(start, out)}/{cfg.steps}"

    results = _run_jobs(_train_job, [(r[3], threads) for r in runs], workers, lambda i: f"train {runs[i][0]}", watch)
    for (name, _out, start, cfg), (ck, wall) in zip(runs, results):
        if start < cfg.steps:
            records.append(
                {
                    "job": f"train {name}",
                    "steps": cfg.steps - start,
                    "wall_s": wall,
                    "steps_per_s": (cfg.steps - start) / max(wall, 1e-9),
                    "device": device,
                    "batch": cfg.batch,
                    "workers": workers,
                }
            )
        dest = checkpoints / "studies" / name
        export_checkpoint(ck, dest, fp16=fp16)
        print(f"  exported {ck} -> {dest}", file=sys.stderr)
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
    p.add_argument(
        "--steps", type=int, default=None, help="train: gradient steps per variant (default: the task's recipe)"
    )
    p.add_argument("--lr", type=float, default=None, help="train: learning rate (default: the task's recipe)")
    p.add_argument("--batch", type=int, default=None, help="train: batch size (default: the task's recipe)")
    p.add_argument(
        "--demo-episodes", type=int, default=None, help="train: demonstrations per task (default: the task's recipe)"
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="train: collections and trainings run at once, each in its own process (default 1: one "
        "after another). On a GPU host, --jobs 11 trains all eleven study checkpoints at once",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="train: torch CPU threads per job (default: the cores / --jobs)"
    )
    p.add_argument("--fp16", action="store_true", help="train: export the checkpoints' weights as float16")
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
        groups = []
        if a.variants or a.demos:
            groups.append((a.tasks, a.variants or VARIANTS, a.demos or "scripted"))
        else:
            for study, (tasks, variants, demos) in NEEDS.items():
                groups.append((tasks or (a.q1_task,), variants, demos))
        # every checkpoint once, all in one run (so --jobs can train them all at once)
        wanted = list(
            dict.fromkeys(
                (t, v, demos)
                for tasks, variants, demos in groups
                for t in tasks
                if t in a.tasks or tasks == (a.q1_task,)
                for v in variants
            )
        )
        if a.jobs < 1:
            p.error(f"--jobs must be >= 1, got {a.jobs}")
        threads = a.threads or max(1, (os.cpu_count() or 1) // a.jobs)
        fields = {"steps": a.steps, "lr": a.lr, "batch": a.batch, "episodes": a.demo_episodes}
        records: list[dict] = []
        try:
            records += train_all(wanted, fields, a.device, threads, ckroot, workers=a.jobs, fp16=a.fp16)
        except ValueError as exc:  # a recipe or a dataset that does not fit it
            p.error(str(exc))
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
