"""The paper's studies as grids of ``lago eval`` runs, with cached results and reports.

Each study is a list of :class:`Point` (a label, the grouping values a table and a plot need, and
the :class:`~lago.eval.run.EvalSpec` of its rollouts). Running a study runs every point through the
real multi-process stack (``run_eval``), reuses a point whose ``runs/studies/<study>/<point>``
already holds a summary of the same command, and writes ``reports/studies/<study>.md`` with our
figures beside the paper's, plus a PNG plot. A point whose checkpoint does not exist is listed in
the report as not run, with the command that trains it (``lago study train``).
"""

from __future__ import annotations

import json
import math
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from lago.eval.experiments import paper
from lago.eval.metrics import wilson_interval
from lago.eval.run import ROOT, EvalSpec

TASKS = ("pick_place", "cup_transfer", "peg_insertion", "box_organizing")
STUDIES = ("q1", "q2", "q3", "long")
REPORTS = ROOT / "reports" / "studies"
RUNS = ROOT / "runs" / "studies"


@dataclass
class Point:
    study: str
    label: str
    keys: dict  # grouping values: variant, task, shift, planner, refiner
    spec: EvalSpec
    result: dict | None = None
    note: str = ""
    wall_s: float = 0.0
    run_dir: Path | None = None  # where its episodes are, once run or found cached

    @property
    def name(self) -> str:
        return self.label.replace(" ", "_").replace("/", "-")


@dataclass
class StudySettings:
    episodes: int = 50
    delay: int = 3  # stepped clock: the δ every study runs at unless it varies it
    seed: int = EvalSpec.seed  # held-out seeds, as lago eval
    device: str = "auto"
    checkpoints: Path = ROOT / "checkpoints"
    q1_task: str = "pick_place"
    tasks: tuple[str, ...] = TASKS
    extra: dict = field(default_factory=dict)
    #: checkpoint name (``<task>[_<demos>]_<variant>``) -> path, chosen over the two defaults
    overrides: dict = field(default_factory=dict)


def checkpoint_path(settings: StudySettings, task: str, variant: str, demos: str = "scripted") -> Path:
    """A study's checkpoint: ``studies/<name>`` (trained by ``lago study train``, so every variant
    has the same budget) when it exists, else the shipped ``<name>``, else the expected path; a
    name in ``settings.overrides`` takes its path instead."""
    suffix = "" if demos == "scripted" else f"_{demos}"
    name = f"{task}{suffix}_{variant}"
    if name in settings.overrides:
        return Path(settings.overrides[name])
    study = settings.checkpoints / "studies" / name
    shipped = settings.checkpoints / name
    if (study / "config.json").exists() or not (shipped / "config.json").exists():
        return study
    return shipped


def _spec(settings: StudySettings, **kw) -> EvalSpec:
    base = dict(
        episodes=settings.episodes,
        seed=settings.seed,
        device=settings.device,
        clock="stepped",
        delay=settings.delay,
        refiner="on",
        planner="none",
    )
    base.update(kw)
    return EvalSpec(**base)


def q1_points(s: StudySettings) -> list[Point]:
    """Shift robustness: SAIL, CFG, LA-CFG under forced A^c shifts 0..4 (planner off, w = 1).

    The clock runs at δ = 0 so the forced shift is the only misalignment of the condition."""
    pts = []
    for v in ("sail", "cfg", "la_cfg"):
        for shift in range(5):
            ck = checkpoint_path(s, s.q1_task, v)
            pts.append(
                Point(
                    "q1",
                    f"{v} s{shift}",
                    {"variant": v, "shift": shift},
                    _spec(s, task=s.q1_task, checkpoint=str(ck), shift=shift, delay=0),
                )
            )
    return pts


def q2_points(s: StudySettings) -> list[Point]:
    """Smoothness: DP against LAGO (planner off), and LAGO without the refiner, on every task."""
    pts = []
    for task in s.tasks:
        pts.append(
            Point(
                "q2",
                f"{task} dp",
                {"task": task, "method": "dp"},
                _spec(s, task=task, checkpoint=str(checkpoint_path(s, task, "dp"))),
            )
        )
        pts.append(
            Point(
                "q2",
                f"{task} lago",
                {"task": task, "method": "lago"},
                _spec(s, task=task, checkpoint=str(checkpoint_path(s, task, "la_cfg"))),
            )
        )
        pts.append(
            Point(
                "q2",
                f"{task} lago no-refiner",
                {"task": task, "method": "lago_no_refiner"},
                _spec(s, task=task, checkpoint=str(checkpoint_path(s, task, "la_cfg")), refiner="off"),
            )
        )
    return pts


def q3_points(s: StudySettings) -> list[Point]:
    """Unseen obstacles: no avoidance, the Local filter and goal-directed planning."""
    pts = []
    for task in s.tasks:
        for planner in ("none", "local", "goal"):
            pts.append(
                Point(
                    "q3",
                    f"{task} {planner}",
                    {"task": task, "planner": planner},
                    _spec(
                        s,
                        task=task,
                        checkpoint=str(checkpoint_path(s, task, "la_cfg")),
                        planner=planner,
                        obstacles=True,
                    ),
                )
            )
    return pts


#: the long-range study's rows: (label, planner, hand-back rule, planner parameters)
LONG_ROWS = (
    ("keyboard none", "none", "–", {}),
    ("keyboard goal", "goal", "d_th", {}),
    # the policy takes over from rest above ĝ instead of mid-approach (TriggerParams.finish_plan)
    ("keyboard goal at-rest", "goal", "at rest", {"finish_plan": True}),
)


def long_points(s: StudySettings) -> list[Point]:
    """Long range: a policy trained on keyboard demonstrations, without goal planning, with it
    (the paper's hand-back at d_th), and with the hand-back once the plan has come to rest."""
    ck = str(checkpoint_path(s, "pick_place", "la_cfg", demos="keyboard"))
    pts = []
    for label, planner, handback, params in LONG_ROWS:
        spec = _spec(
            s,
            task="pick_place",
            checkpoint=ck,
            planner=planner,
            extra_params={"planner": dict(params)} if params else {},
        )
        pts.append(Point("long", label, {"planner": planner, "handback": handback}, spec))
    return pts


POINTS: dict[str, Callable[[StudySettings], list[Point]]] = {
    "q1": q1_points,
    "q2": q2_points,
    "q3": q3_points,
    "long": long_points,
}


def eval_command(spec: EvalSpec) -> str:
    """The ``lago eval`` command line that reproduces one point."""
    ck = Path(spec.checkpoint)
    try:
        ck = ck.resolve().relative_to(ROOT)
    except ValueError:
        pass
    args = [
        "lago",
        "eval",
        "--task",
        spec.task,
        "--checkpoint",
        str(ck),
        "--planner",
        spec.planner,
        "--refiner",
        spec.refiner,
        "--clock",
        spec.clock,
        "--delay",
        str(spec.delay),
        "--shift",
        str(spec.shift),
        "--episodes",
        str(spec.episodes),
        "--seed",
        str(spec.seed),
    ]
    if spec.obstacles:
        args.append("--obstacles")
    if spec.guidance != 1.0:
        args += ["--guidance", str(spec.guidance)]
    for svc, params in sorted(spec.extra_params.items()):
        args += [a for k, v in sorted(params.items()) for a in ("--param", f"{svc}.{k}={json.dumps(v)}")]
    return " ".join(shlex.quote(a) for a in args)


def checkpoint_id(path: str | Path) -> str:
    """A content fingerprint of a checkpoint: cached results of replaced weights are not reused."""
    import hashlib

    from services.inference.policy import resolve_checkpoint

    ck = resolve_checkpoint(path)
    h = hashlib.sha256()
    for f in ("config.json", "normalizer.json", "model.safetensors"):
        with open(ck / f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def run_points(
    points: list[Point],
    runs_dir: Path = RUNS,
    rerun: bool = False,
    progress: Callable[[str], None] = print,
    cached_only: bool = False,
) -> list[Point]:
    """Evaluate every point whose checkpoint exists (cached by command); fill ``result``.

    ``cached_only``: load cached points and run nothing (for rewriting reports)."""
    from lago.eval.run import run_eval

    for i, pt in enumerate(points):
        cmd = eval_command(pt.spec)
        pt.spec.name = pt.name
        d = runs_dir / pt.study
        summary = d / pt.name / "summary.json"
        pt.run_dir = d / pt.name
        ck = Path(pt.spec.checkpoint)
        if not (ck / "config.json").exists() and not (ck / "latest.json").exists():
            pt.note = f"not run: no checkpoint at {ck.relative_to(ROOT) if ck.is_relative_to(ROOT) else ck}"
            progress(f"[{i + 1}/{len(points)}] {pt.label}: {pt.note}")
            continue
        ck_id = checkpoint_id(ck)
        if summary.exists() and not rerun:
            saved = json.loads(summary.read_text())
            if saved.get("command") == cmd and saved.get("checkpoint_id") == ck_id:
                pt.result = saved["aggregate"]
                pt.wall_s = float(saved.get("wall_s", 0.0))
                progress(f"[{i + 1}/{len(points)}] {pt.label}: cached (sr {pt.result['sr']:.2f})")
                continue
        if cached_only:
            pt.note = "not run yet"
            continue
        progress(f"[{i + 1}/{len(points)}] {pt.label}: {cmd}")
        t0 = time.monotonic()
        agg, _, run_dir = run_eval(pt.spec, d, live=False, command=cmd)
        pt.wall_s = time.monotonic() - t0
        pt.result = agg
        saved = json.loads(summary.read_text()) if summary.exists() else {"aggregate": agg}
        saved.update(command=cmd, wall_s=pt.wall_s, checkpoint_id=ck_id)
        summary.write_text(json.dumps(saved, indent=1, default=_json_default))
        progress(
            f"    sr {agg['sr']:.2f} con {_fmt(agg['con'])} isj {_fmt(agg['isj'])} "
            f"collisions {agg['collisions']:.0f} ({pt.wall_s:.0f} s)"
        )
    return points


def _json_default(o):  # noqa: ANN001, ANN202 - numpy scalars in the aggregate
    try:
        return o.item()
    except AttributeError:
        return str(o)


def _fmt(v, digits: int = 3) -> str:  # noqa: ANN001
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float) and (abs(v) >= 1e4 or (0 < abs(v) < 1e-3)):
        return f"{v:.2e}"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


# --------------------------------------------------------------------------- reports
def _r(pt: Point | None, key: str) -> str:
    if pt is None or pt.result is None:
        return "—"
    return _fmt(pt.result.get(key))


def _count(pt: Point | None, key: str) -> str:
    """A count (stored as a float in the aggregate) as an integer."""
    if pt is None or pt.result is None or pt.result.get(key) is None:
        return "—"
    return f"{pt.result[key]:.0f}"


def _sr(pt: Point | None) -> str:
    """SR with its Wilson 95 % interval, e.g. "0.860 (0.738–0.930)"."""
    if pt is None or pt.result is None:
        return "—"
    ci = pt.result.get("sr_ci95")
    if ci is None:  # a result cached before the interval was part of the aggregate
        n = int(pt.result["episodes"])
        ci = wilson_interval(int(round(pt.result["sr"] * n)), n)
    return f"{_fmt(pt.result['sr'])} ({ci[0]:.3f}–{ci[1]:.3f})"


def _by_body(pt: Point | None) -> str:
    """Contact onsets per arm body, e.g. "hand 3, link6 1" ("–" for none)."""
    if pt is None or pt.result is None:
        return "—"
    counts = pt.result.get("collisions_by_body") or {}
    return ", ".join(f"{k.removesuffix('_body')} {v:g}" for k, v in counts.items() if v) or "–"


def _outcomes(pt: Point | None) -> str:
    """How the episodes ended, e.g. "ok 1, fail 5, time 14" (fail: the task's own failure, such as a
    spill; time: the time limit)."""
    out = (pt.result or {}).get("outcomes") if pt is not None else None
    if not out:
        return "—"
    short = {"success": "ok", "failure": "fail", "timeout": "time", "aborted": "abort"}
    return ", ".join(f"{short.get(k, k)} {int(v)}" for k, v in out.items() if int(v))


def _find(points: list[Point], **keys) -> Point | None:
    for p in points:
        if all(p.keys.get(k) == v for k, v in keys.items()):
            return p
    return None


def _header(study: str, title: str, points: list[Point], cli: str) -> list[str]:
    ran = [p for p in points if p.result is not None]
    lines = [f"# {title}", "", "Produced by:", "", "```", cli, "```", ""]
    if ran:
        eps = sorted({int(p.result["episodes"]) for p in ran})
        lines.append(
            f"Rollouts per point: {', '.join(map(str, eps))}; stepped clock; seeds from {points[0].spec.seed}. "
            f"Wall time of the points run: {sum(p.wall_s for p in ran) / 60:.1f} min."
        )
        lines.append("")
    lines.append(
        "Each point is one `lago eval` through the multi-process stack; its command is in the table "
        f"below and its plots are under `runs/studies/{study}/<point>/`."
    )
    lines.append("")
    return lines


def _commands(points: list[Point]) -> list[str]:
    lines = ["## Points", "", "| point | status | command |", "|---|---|---|"]
    for p in points:
        status = "ran" if p.result is not None else (p.note or "not run")
        lines.append(f"| {p.label} | {status} | `{eval_command(p.spec)}` |")
    return lines + [""]


def report_q1(points: list[Point], cli: str) -> str:
    lines = _header("q1", "Q1: robustness to shifted future-action conditions", points, cli)
    lines += [
        "| variant | "
        + " | ".join(f"s={s} SR" for s in range(5))
        + " | "
        + " | ".join(f"s={s} CON" for s in range(5))
        + " |",
        "|---|" + "---|" * 10,
    ]
    for v in ("sail", "cfg", "la_cfg"):
        row = [_r(_find(points, variant=v, shift=s), "sr") for s in range(5)]
        row += [_r(_find(points, variant=v, shift=s), "con") for s in range(5)]
        lines.append(f"| {v} | " + " | ".join(row) + " |")
    lines += [
        "",
        f"Paper: {paper.Q1_CLAIM}",
        "",
        "CON is on normalized actions (the paper's convention is not stated).",
        "",
    ]
    return "\n".join(lines + _commands(points))


def report_q2(points: list[Point], cli: str) -> str:
    lines = _header("q2", "Q2: smoothness, DP against LAGO (planner off)", points, cli)
    lines += [
        "| task | method | SR (95 % CI) | ATR s | CON | CON pos m | ISJ (100 Hz) | ISJ (10 Hz) | outcomes | paper SR | paper ATR "
        "| paper CON | paper ISJ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task in sorted({p.keys["task"] for p in points}, key=TASKS.index):
        for method in ("dp", "lago", "lago_no_refiner"):
            pt = _find(points, task=task, method=method)
            ref = paper.TABLE_I.get(task, {}).get(method)
            if method == "lago_no_refiner" and task == "box_organizing":
                ref_cells = ["—", "—", _fmt(paper.NO_REFINER_BOX["con"]), _fmt(paper.NO_REFINER_BOX["isj"], 2)]
            elif ref is None:
                ref_cells = ["—"] * 4
            else:
                ref_cells = [_fmt(ref[0], 2), _fmt(ref[1], 2), _fmt(ref[2], 4), _fmt(ref[3], 2)]
            lines.append(
                f"| {task} | {method} | {_sr(pt)} | {_r(pt, 'atr_s')} | {_r(pt, 'con')} | "
                f"{_r(pt, 'con_pos_m')} | {_r(pt, 'isj')} | {_r(pt, 'isj_action')} | {_outcomes(pt)} | "
                + " | ".join(ref_cells)
                + " |"
            )
    lines += [
        "",
        "The paper's figures are from real robots (Table I); its units for CON and ISJ are not stated. "
        "Ours: CON on normalized actions (each task's own action normalizer, so CON is comparable "
        "between methods of one task, not between tasks), CON pos on the position dims in metres; "
        "ISJ of the commanded end-effector position in m²/s⁵, at the 100 Hz control rate and, for "
        "scale, of the executed actions at the 10 Hz action rate.",
        "",
    ]
    return "\n".join(lines + _commands(points))


def report_q3(points: list[Point], cli: str) -> str:
    lines = _header("q3", "Q3: unseen obstacles", points, cli)
    lines += [
        "| task | planner | SR (95 % CI) | collisions (contact onsets, total) | onsets by body | outcomes | paper SR |",
        "|---|---|---|---|---|---|---|",
    ]
    for task in sorted({p.keys["task"] for p in points}, key=TASKS.index):
        for planner in ("none", "local", "goal"):
            pt = _find(points, task=task, planner=planner)
            ref = paper.TABLE_II.get(task, {}).get(planner)
            lines.append(
                f"| {task} | {planner} | {_sr(pt)} | {_count(pt, 'collisions')} | {_by_body(pt)} | {_outcomes(pt)} | "
                f"{_fmt(ref, 2) if ref is not None else '—'} |"
            )
    lines += [
        "",
        "Paper: Table II (real robot; no pick-and-place column). `none` = No-Avoid, `local` = Local, "
        "`goal` = Goal-Directed. Onsets by body: where the robot names the body that touched the "
        "obstacle (the simulator does, per link); the planner keeps the arm's parts clear when the "
        "robot describes them (`robot_sim.arm_model`).",
        "",
    ]
    return "\n".join(lines + _commands(points))


def episode_paths(pt: Point | None, successes_only: bool = True) -> list[np.ndarray]:
    """The executed end-effector paths (M, 3) of a point's episodes (successful ones by default)."""
    from lago.eval.metrics import load_run

    if pt is None or pt.run_dir is None or not (pt.run_dir / "episodes").is_dir():
        return []
    return [
        np.asarray(log.ee_pos, dtype=np.float64)
        for log, summ in load_run(pt.run_dir / "episodes")
        if log.ee_pos is not None and len(log.ee_pos) > 1 and (not successes_only or summ.get("outcome") == "success")
    ]


def path_figures(pt: Point | None) -> dict:
    """Mean path length and axis-aligned share over a point's successful episodes."""
    from lago.eval.metrics import path_shape

    shapes = [path_shape(p) for p in episode_paths(pt)]
    if not shapes:
        return {"n": 0, "length_m": None, "aligned_frac": None}
    return {
        "n": len(shapes),
        "length_m": float(np.mean([s["length_m"] for s in shapes])),
        "aligned_frac": float(np.nanmean([s["aligned_frac"] for s in shapes])),
    }


def report_long(points: list[Point], cli: str) -> str:
    lines = _header("long", "Long-range motion: keyboard demonstrations, with and without goal planning", points, cli)
    lines += [
        "| planner | hand-back | SR | outcomes | ATR s | ISJ | path length m | axis-aligned share of the path |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, planner, handback, _ in LONG_ROWS:
        pt = _find(points, planner=planner, handback=handback)
        f = path_figures(pt)
        lines.append(
            f"| {planner} | {handback} | {_r(pt, 'sr')} | {_outcomes(pt)} | {_r(pt, 'atr_s')} | "
            f"{_r(pt, 'isj')} | {_fmt(f['length_m'])} | {_fmt(f['aligned_frac'])} |"
        )
    lines += [
        "",
        "Hand-back: `d_th`, the paper's rule (the policy takes over as soon as ĝ is within d_th "
        "with a free line of sight, mid-approach); `at rest`, the plan keeps the hand until it has "
        "come to rest above ĝ (`--param planner.finish_plan=true`).",
        "",
        "Path figures are means over the successful episodes (`lago.eval.metrics.path_shape`: 0.1 s "
        "displacements of the executed end effector, pauses under 5 mm left out; a displacement is "
        "axis-aligned when one axis carries ≥ 95 % of it). `long_paths.png` overlays the paths.",
        "",
        f"Paper: {paper.LONG_RANGE_CLAIM}",
        "",
    ]
    return "\n".join(lines + _commands(points))


def plot_long_paths(points: list[Point], path: Path, per_point: int = 4) -> bool:
    """Top and side views of the first successful episodes' paths, one colour per planner."""
    groups = [(p.label.removeprefix("keyboard "), episode_paths(p)[:per_point]) for p in points]
    if not any(paths for _, paths in groups):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for (name, paths), colour in zip(groups, ("tab:orange", "tab:blue", "tab:green")):
        for i, p in enumerate(paths):
            kw = {"label": f"planner {name}"} if i == 0 else {}
            axes[0].plot(p[:, 0], p[:, 1], color=colour, lw=1, alpha=0.8, **kw)
            axes[1].plot(p[:, 0], p[:, 2], color=colour, lw=1, alpha=0.8)
    for ax, (xl, yl) in zip(axes, (("x [m]", "y [m]"), ("x [m]", "z [m]"))):
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].set_title("top view")
    axes[1].set_title("side view")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Executed end-effector paths, first {per_point} successful episodes per planner")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


REPORTERS = {"q1": report_q1, "q2": report_q2, "q3": report_q3, "long": report_long}


def plot(study: str, points: list[Point], path: Path) -> bool:
    """One PNG per study; False when nothing ran."""
    ran = [p for p in points if p.result is not None]
    if not ran:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if study == "q1":
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for v in ("sail", "cfg", "la_cfg"):
            xs = [s for s in range(5) if (pt := _find(points, variant=v, shift=s)) and pt.result]
            if not xs:
                continue
            for ax, key in zip(axes, ("sr", "con")):
                ax.plot(xs, [_find(points, variant=v, shift=s).result[key] for s in xs], "o-", label=v)
        for ax, key in zip(axes, ("SR", "CON (normalized)")):
            ax.set_xlabel("forced shift s [steps]")
            ax.set_ylabel(key)
            ax.grid(alpha=0.3)
        axes[0].legend()
    else:
        keys = {"q2": ("sr", "con", "isj"), "q3": ("sr", "collisions"), "long": ("sr", "atr_s")}[study]
        fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.4))
        labels = [p.label for p in ran]
        for ax, key in zip(axes, keys):
            vals = [p.result.get(key) if p.result.get(key) is not None else float("nan") for p in ran]
            ax.bar(range(len(ran)), vals, color="tab:blue")
            ax.set_xticks(range(len(ran)), labels, rotation=60, ha="right", fontsize=7)
            ax.set_title(key)
            if key == "isj":
                ax.set_yscale("log")
            ax.grid(alpha=0.3, axis="y")
    fig.suptitle(
        {
            "q1": "Q1: shifted future-action conditions",
            "q2": "Q2: smoothness (planner off)",
            "q3": "Q3: unseen obstacles",
            "long": "Long range (keyboard demonstrations)",
        }[study]
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_report(study: str, points: list[Point], cli: str, out_dir: Path = REPORTS) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    text = REPORTERS[study](points, cli)
    png = out_dir / f"{study}.png"
    if plot(study, points, png):
        text += f"\n![{study}]({png.name})\n"
    if study == "long" and plot_long_paths(points, out_dir / "long_paths.png"):
        text += "\n![paths](long_paths.png)\n"
    path = out_dir / f"{study}.md"
    path.write_text(text)
    data = [
        {
            "label": p.label,
            "keys": p.keys,
            "command": eval_command(p.spec),
            "result": p.result,
            "note": p.note,
            "wall_s": p.wall_s,
        }
        for p in points
    ]
    (out_dir / f"{study}.json").write_text(json.dumps(data, indent=1, default=_json_default))
    return path
