"""Evaluation reports: ``summary.md`` / ``summary.json`` and plots for one run directory.

The run directory holds the simulator's per-episode logs (``episode_NNNN.json`` + ``.npz``);
metrics come from :mod:`lago.eval.metrics`. Plots use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Sequence, TextIO

import numpy as np

from common.geometry import quat_to_matrix
from common.episode_log import EpisodeLog
from lago.eval.metrics import AGGREGATE_KEYS, load_episode, parse_obstacles

__all__ = ["write_report", "print_table", "format_table", "obstacle_outline"]

SOURCE_COLORS = {"policy": "tab:blue", "planner": "tab:orange", "local_filter": "tab:green", "hold": "0.6"}
_OTHER_COLOR = "tab:purple"
DT_ACTION = 0.1

_AGG_ROWS = (
    ("episodes", "episodes", "{:d}"),
    ("sr", "SR", "{:.3f}"),
    ("atr_s", "ATR [s]", "{:.2f}"),
    ("con", "CON", "{:.4g}"),
    ("con_pos_m", "CON pos [m]", "{:.4g}"),
    ("isj", "ISJ [m^2/s^5]", "{:.4g}"),
    ("collisions", "collisions", "{:g}"),
    ("starvation", "starvation", "{:g}"),
    ("stale", "stale chunks", "{:g}"),
)


# ----------------------------------------------------------------------------- text
def _fmt(v, spec: str = "{:.4g}") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "n/a"
    try:
        return spec.format(int(v) if spec == "{:d}" else v)
    except (ValueError, TypeError):
        return str(v)


def _by_body(counts: dict) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in counts.items())


def format_table(aggregate: dict, title: str | None = None) -> str:
    """The aggregate as a fixed-width two-column table (the string :func:`print_table` prints)."""
    missing = [k for k in AGGREGATE_KEYS if k not in aggregate]
    if missing:
        raise ValueError(f"aggregate: missing keys {missing}")
    rows = [(label, _fmt(aggregate[k], spec)) for k, label, spec in _AGG_ROWS]
    if aggregate.get("con_space") == "raw":
        rows[3] = ("CON (raw actions)", rows[3][1])
    if aggregate.get("sr_ci95"):
        lo, hi = aggregate["sr_ci95"]
        rows.insert(2, ("SR 95% CI (Wilson)", f"{lo:.3f}-{hi:.3f}"))
    if aggregate.get("sources"):
        rows.append(("chunk sources", ", ".join(f"{k}={v}" for k, v in aggregate["sources"].items())))
    if aggregate.get("collisions_by_body"):
        rows.append(("collisions by body", _by_body(aggregate["collisions_by_body"])))
    if aggregate.get("collisions_by_source"):
        rows.append(("collisions by chunk source", _by_body(aggregate["collisions_by_source"])))
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    line = "+" + "-" * (w0 + 2) + "+" + "-" * (w1 + 2) + "+"
    out = []
    if title:
        out.append(title)
    out += [line, f"| {'metric'.ljust(w0)} | {'value'.rjust(w1)} |", line]
    out += [f"| {a.ljust(w0)} | {b.rjust(w1)} |" for a, b in rows]
    out.append(line)
    return "\n".join(out)


def print_table(aggregate: dict, title: str | None = None, file: TextIO | None = None) -> str:
    """Print the aggregate metrics as a fixed-width table (stdout by default); returns the text."""
    text = format_table(aggregate, title)
    print(text, file=file if file is not None else sys.stdout, flush=True)
    return text


_EP_COLS = (
    ("episode", "ep", "{:d}"),
    ("seed", "seed", "{:d}"),
    ("outcome", "outcome", "{}"),
    ("time_s", "time [s]", "{:.2f}"),
    ("con", "CON", "{:.4g}"),
    ("con_pos_m", "CON pos [m]", "{:.4g}"),
    ("isj", "ISJ", "{:.4g}"),
    ("collisions", "collisions", "{:g}"),
    ("starvation", "starvation", "{:g}"),
    ("stale", "stale", "{:g}"),
    ("n_boundaries", "boundaries", "{:d}"),
)


def _markdown(episodes: Sequence[dict], agg: dict, title: str, command: str, plots: dict) -> str:
    L = [f"# {title}", "", "Produced by:", "", "```", command, "```", "", "## Aggregate", ""]
    L += ["| metric | value |", "|---|---|"]
    L += [f"| {label} | {_fmt(agg.get(k), spec)} |" for k, label, spec in _AGG_ROWS]
    if agg.get("sr_ci95"):
        L.append(f"| SR 95 % CI (Wilson) | {agg['sr_ci95'][0]:.3f}–{agg['sr_ci95'][1]:.3f} |")
    for k, label in (
        ("con_success", "CON (successful)"),
        ("con_pos_m_success", "CON pos [m] (successful)"),
        ("isj_success", "ISJ (successful)"),
        ("isj_ee", "ISJ measured EE"),
    ):
        if k in agg:
            L.append(f"| {label} | {_fmt(agg[k])} |")
    if "outcomes" in agg:
        L.append("| outcomes | " + ", ".join(f"{k}={v}" for k, v in agg["outcomes"].items()) + " |")
    if agg.get("collisions_by_body"):
        L.append(f"| collisions by body | {_by_body(agg['collisions_by_body'])} |")
    if agg.get("collisions_by_source"):
        L.append(f"| collisions by chunk source | {_by_body(agg['collisions_by_source'])} |")
    if agg.get("sources"):
        L.append("| chunk sources | " + ", ".join(f"{k}={v}" for k, v in agg["sources"].items()) + " |")
    L += [
        "",
        f"CON is on {'normalized ([-1, 1]) ' if agg.get('con_space') == 'normalized' else agg.get('con_space', 'raw') + ' '}"
        "actions: per boundary the Frobenius norm of the committed-minus-new (T_f x 10) block, averaged "
        "over accepted boundaries with a committed block, then over rollouts. CON pos: the same on "
        "position, in metres. ISJ: integrated squared jerk of the commanded EE position at the control "
        "rate (m^2/s^5), averaged over rollouts. ATR: mean time of successful rollouts. Collisions, "
        "starvation and stale chunks are totals over the run.",
        "",
        "## Episodes",
        "",
        "| " + " | ".join(c[1] for c in _EP_COLS) + " | sources |",
        "|" + "---|" * (len(_EP_COLS) + 1),
    ]
    for e in episodes:
        cells = [_fmt(e.get(k), spec) for k, _, spec in _EP_COLS]
        src = ", ".join(f"{k}={v}" for k, v in e.get("sources", {}).items()) or "-"
        L.append("| " + " | ".join(cells) + f" | {src} |")
    if "delta_hist" in agg:
        h = agg["delta_hist"]
        top = agg.get("delta_max_bin", len(h) - 1)
        L += [
            "",
            "## δ histogram (steps)",
            "",
            "| δ | " + " | ".join((f">={i}" if i == top else str(i)) for i in range(len(h))) + " |",
            "|" + "---|" * (len(h) + 1),
            "| count | " + " | ".join(str(c) for c in h) + " |",
        ]
    if plots:
        L += ["", "## Plots", ""]
        L += [f"![{name}]({Path(p).name})" for name, p in plots.items()]
    return "\n".join(L) + "\n"


def _json_safe(x):
    """NaN/inf -> None and numpy scalars -> Python, so summary.json is strict JSON."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# ----------------------------------------------------------------------------- geometry for plots
def _unit_sphere(n: int = 240) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], -1)


def _hull2d(pts: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2-D points, monotone chain."""
    P = np.unique(np.round(pts, 12), axis=0)
    if len(P) < 3:
        return P
    P = P[np.lexsort((P[:, 1], P[:, 0]))]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in P:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in P[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def obstacle_outline(ob: dict, axes: tuple[int, int]) -> np.ndarray:
    """Outline (K, 2) of an obstacle's projection onto world axes ``axes`` (e.g. (0, 1) = top view).

    All four primitives are convex, so the projection is the convex hull of projected surface points.
    """
    kind = ob.get("kind")
    size = np.asarray(ob.get("size", []), dtype=np.float64).reshape(-1)
    pos = np.asarray(ob.get("pos", (0, 0, 0)), dtype=np.float64).reshape(3)
    R = quat_to_matrix(np.asarray(ob.get("quat", (1, 0, 0, 0)), dtype=np.float64))
    if kind == "box":
        if size.size != 3:
            raise ValueError(f"obstacle: box size must have 3 half-extents, got {size.size}")
        local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
    elif kind == "sphere":
        local = _unit_sphere() * size[0]
    elif kind == "cylinder":
        if size.size != 2:
            raise ValueError("obstacle: cylinder size must be [radius, half-height]")
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        ring = np.stack([np.cos(a) * size[0], np.sin(a) * size[0], np.zeros_like(a)], -1)
        local = np.concatenate([ring + [0, 0, size[1]], ring - [0, 0, size[1]]])
    elif kind == "capsule":
        if size.size != 2:
            raise ValueError("obstacle: capsule size must be [radius, half-length]")
        s = _unit_sphere() * size[0]
        local = np.concatenate([s + [0, 0, size[1]], s - [0, 0, size[1]]])
    else:
        raise ValueError(f"obstacle: unknown kind {kind!r}")
    world = local @ R.T + pos
    return _hull2d(world[:, list(axes)])


# ----------------------------------------------------------------------------- plots
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _arr(a, dtype, default=()) -> np.ndarray:
    return np.asarray(default if a is None else a, dtype=dtype)


def _step_times(log: EpisodeLog, steps: np.ndarray) -> np.ndarray:
    """Seconds at step time ``steps`` (action k is the target at step time k), from the tick log."""
    tau = _arr(log.tau, np.float64)
    t = _arr(log.t, np.float64)
    steps = np.asarray(steps, dtype=np.float64)
    if tau.size < 2:
        return steps * DT_ACTION
    out = np.interp(steps, tau, t)
    # beyond the log, extrapolate at the nominal action period
    out = np.where(steps > tau[-1], t[-1] + (steps - tau[-1]) * DT_ACTION, out)
    return np.where(steps < tau[0], t[0] + (steps - tau[0]) * DT_ACTION, out)


def _tick_sources(log: EpisodeLog) -> list[str]:
    """Source of the chunk driving each tick: the last accepted boundary with effect step <= tick step."""
    step = _arr(log.step, np.int64)
    chunk = _arr(log.chunk, np.int64, np.full(step.shape, -1))
    acc = _arr(log.accepted, bool).reshape(-1)
    eff = _arr(log.effect, np.int64).reshape(-1)[acc] if acc.size and log.effect is not None else np.zeros(0, int)
    src = _arr(log.source, str).reshape(-1)
    src = src[acc] if src.size == acc.size and acc.size else np.full(eff.shape, "policy")
    order = np.argsort(eff, kind="stable")
    eff, src = eff[order], src[order]
    idx = np.searchsorted(eff, step, side="right") - 1
    out = []
    for i, c in zip(idx, chunk):
        out.append("hold" if c < 0 or i < 0 else (str(src[i]) or "policy"))
    return out


def _plot_delta_hist(agg: dict, episodes: Sequence[dict], path: Path) -> None:
    plt = _plt()
    h = list(agg.get("delta_hist", []))
    top = int(agg.get("delta_max_bin", max(len(h) - 1, 0)))
    stale = np.zeros(len(h), dtype=int)
    for e in episodes:
        for d in e.get("stale_deltas", []):
            stale[min(int(d), top)] += 1
    total = np.asarray(h, dtype=int)
    x = np.arange(len(h))
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.bar(x, total - stale, color="tab:blue", label="accepted")
    ax.bar(x, stale, bottom=total - stale, color="tab:red", label="stale")
    ax.set_xticks(x, [f"≥{i}" if i == top else str(i) for i in x], fontsize=7)
    ax.set_xlabel("δ (steps)")
    ax.set_ylabel("chunks")
    ax.set_title(f"δ histogram ({int(total.sum())} chunks)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_chunk_overlay(log: EpisodeLog, summary: dict, path: Path, max_boundaries: int = 10) -> None:
    plt = _plt()
    cmd = np.asarray(log.cmd, dtype=np.float64)
    t = _arr(log.t, np.float64, np.arange(cmd.shape[0]) * 0.01)
    acc = np.asarray(log.accepted, dtype=bool).reshape(-1)
    obs = _arr(log.obs_step, np.int64, np.zeros(acc.size)).reshape(-1)
    com = np.asarray(log.committed, dtype=np.float64)
    new = np.asarray(log.new, dtype=np.float64)
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), dpi=100, sharex=True)
    T_f = com.shape[1] if com.ndim == 3 else 0
    # a readable window: the first boundaries that have a committed block (all of them if few)
    full = [b for b in range(acc.size) if np.all(np.isfinite(com[b]))]
    show = (
        list(range(acc.size))
        if len(full) <= max_boundaries
        else [b for b in range(acc.size) if full[0] <= b <= full[max_boundaries - 1]]
    )
    window = None
    if show and len(show) < acc.size:
        ts0 = _step_times(log, obs[show[0]] + np.arange(T_f))
        ts1 = _step_times(log, obs[show[-1]] + np.arange(T_f))
        window = (ts0[0] - 1.0, ts1[-1] + 1.0)
    for i, ax in enumerate(axes):
        ax.plot(t, cmd[:, i], color="0.3", lw=1.0, label="executed command")
        labelled: set[str] = set()

        def once(name: str) -> str | None:
            if name in labelled:
                return None
            labelled.add(name)
            return name

        for b in show:
            ts = _step_times(log, obs[b] + np.arange(T_f))
            if np.all(np.isfinite(com[b])):
                ax.plot(ts, com[b, :, i], "o-", color="tab:green", ms=2.5, lw=0.8, label=once("committed $A^c_t$"))
            if acc[b]:
                ax.plot(ts, new[b, :, i], "x-", color="tab:red", ms=3, lw=0.8, label=once("new chunk $A_t[0:T_f]$"))
            else:
                ax.plot(ts, new[b, :, i], "x:", color="tab:pink", ms=3, lw=0.8, label=once("stale chunk"))
        ax.set_ylabel(f"{'xyz'[i]} [m]")
        if window is not None:
            ax.set_xlim(*window)
            m = (t >= window[0]) & (t <= window[1])
            vals = (
                [cmd[m, i]] + [com[b, :, i] for b in show if np.all(np.isfinite(com[b]))] + [new[b, :, i] for b in show]
            )
            v = np.concatenate([np.ravel(x) for x in vals]) if vals else np.zeros(1)
            pad = max(0.02, 0.05 * float(np.ptp(v)))
            ax.set_ylim(float(v.min()) - pad, float(v.max()) + pad)
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"chunk boundaries: episode {summary.get('episode', '?')} ({summary.get('outcome', '?')})")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_trajectory(eps: Sequence[tuple[dict, dict]], path: Path) -> None:
    plt = _plt()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), dpi=100)
    views = (((0, 1), "top view", "x [m]", "y [m]"), ((0, 2), "side view", "x [m]", "z [m]"))
    seen_obs: set[str] = set()
    used: set[str] = set()
    for log, _summary in eps:
        raw = json.dumps(parse_obstacles(log), sort_keys=True)
        if raw in seen_obs:
            continue
        seen_obs.add(raw)
        for ob in parse_obstacles(log):
            for ax, (dims, *_r) in zip(axes, views):
                ax.add_patch(Polygon(obstacle_outline(ob, dims), closed=True, fc="gold", ec="0.3", alpha=0.45, lw=0.8))
    for k, (log, summary) in enumerate(eps):
        ee = _arr(log.ee_pos, np.float64, np.zeros((0, 3)))
        if len(ee) < 2:
            continue
        srcs = _tick_sources(log)
        colors = [SOURCE_COLORS.get(s, _OTHER_COLOR) for s in srcs[:-1]]
        used.update(srcs)
        for ax, (dims, *_r) in zip(axes, views):
            xy = ee[:, list(dims)]
            segs = np.stack([xy[:-1], xy[1:]], axis=1)
            ax.add_collection(LineCollection(segs, colors=colors, linewidths=1.4))
            ax.plot(*xy[0], "k^", ms=5)
            ax.plot(*xy[-1], "ko" if summary.get("outcome") == "success" else "kx", ms=5)
            ax.annotate(str(summary.get("episode", k)), xy[-1], fontsize=7, xytext=(3, 3), textcoords="offset points")
    for ax, (_dims, name, xl, yl) in zip(axes, views):
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=SOURCE_COLORS.get(s, _OTHER_COLOR), lw=2, label=s) for s in sorted(used)]
    handles += [
        Line2D([], [], color="k", marker="^", ls="", label="start"),
        Line2D([], [], color="k", marker="o", ls="", label="end (success)"),
        Line2D([], [], color="k", marker="x", ls="", label="end (other)"),
    ]
    if seen_obs and any(s != "[]" for s in seen_obs):
        handles.append(Patch(fc="gold", ec="0.3", alpha=0.45, label="obstacle"))
    axes[1].legend(handles=handles, fontsize=7, loc="best")
    fig.suptitle("executed end-effector paths (colour = chunk source)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------- entry point
def write_report(
    run_dir,
    episodes_metrics: Sequence[dict],
    aggregate: dict,
    title: str,
    command: str,
    out_dir=None,
    overlay_episode: int | None = None,
    max_trajectories: int = 4,
) -> dict[str, Path]:
    """Write ``summary.md``, ``summary.json`` and the plots for a run; returns {name: path}.

    ``run_dir`` holds the episode logs the plots read; files go to ``out_dir`` (default
    ``run_dir``). ``overlay_episode``: episode for ``chunk_overlay.png`` (default: the one with
    the most accepted boundaries that have a committed block). ``max_trajectories``: episodes in
    ``trajectory.png`` (the first ones).
    """
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir
    out.mkdir(parents=True, exist_ok=True)
    eps = list(episodes_metrics)
    if not eps:
        raise ValueError("episodes_metrics: empty")
    missing = [k for k in AGGREGATE_KEYS if k not in aggregate]
    if missing:
        raise ValueError(f"aggregate: missing keys {missing}")
    paths: dict[str, Path] = {}
    plots: dict[str, Path] = {}

    plots["delta_hist"] = out / "delta_hist.png"
    _plot_delta_hist(aggregate, eps, plots["delta_hist"])

    ids = [int(e["episode"]) for e in eps]
    if overlay_episode is None:
        overlay_episode = max(eps, key=lambda e: (e.get("n_con", 0), -int(e["episode"])))["episode"]
    if int(overlay_episode) not in ids:
        raise ValueError(f"overlay_episode: {overlay_episode} is not among the episodes")
    log, summary = load_episode(run_dir, int(overlay_episode))
    plots["chunk_overlay"] = out / "chunk_overlay.png"
    _plot_chunk_overlay(log, summary, plots["chunk_overlay"])

    if max_trajectories < 1:
        raise ValueError("max_trajectories: must be >= 1")
    traj = [load_episode(run_dir, i) for i in ids[:max_trajectories]]
    plots["trajectory"] = out / "trajectory.png"
    _plot_trajectory(traj, plots["trajectory"])

    paths["summary_md"] = out / "summary.md"
    paths["summary_md"].write_text(_markdown(eps, aggregate, title, command, plots))
    paths["summary_json"] = out / "summary.json"
    doc = {"title": title, "command": command, "aggregate": aggregate, "episodes": eps}
    paths["summary_json"].write_text(json.dumps(_json_safe(doc), indent=1, allow_nan=False))
    paths.update(plots)
    return paths
