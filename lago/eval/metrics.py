"""Evaluation metrics (paper §IV "Evaluation Metrics", DESIGN §7): SR, ATR, CON, ISJ.

Pure numpy: arrays in, numbers out. The per-episode inputs are the files the simulator service
writes for each rollout (``episode_NNNN.json`` summary + the episode log, ``common.episode_log``;
see :func:`load_episode`).

Definitions used here
---------------------
- **SR**: fraction of rollouts whose outcome is ``success``. Every rollout counts in the
  denominator, including ``timeout``, ``failure`` and ``aborted`` ones.
- **ATR**: mean duration (simulated seconds, ``time_s``) of the successful rollouts; NaN when
  there are none.
- **CON** (paper: ``||A^c_t - A_t^{0:T_f-1}||``): for each chunk boundary, the norm of the
  (T_f, D) difference block between the actions that were committed for steps t..t+T_f-1 and the
  new chunk's first T_f actions for the same steps. The paper writes one unsubscripted norm of the
  whole overlapping block, so the default is the Frobenius norm of the block (the L2 norm of the
  flattened T_f*D vector); ``reduce="step_mean"`` gives the mean over the T_f steps of the
  per-step L2 norm instead, for comparison. CON of a rollout is the mean over its boundaries that
  were accepted and had a full committed block (the first chunk of an episode has none; a stale
  chunk is never executed, so it makes no boundary). On normalized actions (the policy's
  min/max -> [-1, 1] normalizer) when a scale is given; ``con_pos`` is the same on the three
  position dims in metres.
- **ISJ** (paper: ``∫_0^T ||d³A/dt³||²₂ dt``): on the executed (commanded) end-effector position
  at the times the episode log records for each command (``log_t``: the measured send time on
  the realtime clock, the nominal tick time on the stepped one). The realtime loop skips
  overdue ticks, so those times are not one control period apart; the jerk of each four
  consecutive samples is 6 × their third divided difference (the third derivative of the cubic
  through them, exact for cubic motion on any spacing and the usual ``Δ³p / dt³`` on a uniform
  grid), and ISJ sums ``||j_i||²`` times the stencil's middle interval (the intervals tile the
  log once, so the sum is a Riemann sum of the integral). Divided differences rather than
  resampling onto a uniform grid: interpolation across a skipped stretch would put a kink, and
  so jerk, where the command had none. A log without times (old logs) falls back to samples one
  control period apart. Only interior samples are used (M samples give M-3 jerk values);
  nothing is padded, because padding with a hold would invent jerk at the rollout's ends. Fewer
  than 4 samples give 0.
- Run-level CON and ISJ: the mean over rollouts (all rollouts with a defined value, as the paper
  reports them over its 20 rollouts per setting); the means over successful rollouts only are
  reported alongside under ``con_success`` / ``isj_success``.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from common.episode_log import EpisodeLog, as_episode_log, episode_paths

__all__ = [
    "OUTCOMES",
    "RANGE_EPS",
    "AGGREGATE_KEYS",
    "success_rate",
    "wilson_interval",
    "average_time",
    "con",
    "con_pos",
    "isj",
    "path_shape",
    "delta_histogram",
    "latency_percentiles",
    "action_scale_from_normalizer",
    "episode_metrics",
    "aggregate",
    "load_episode",
    "load_run",
    "parse_obstacles",
]

OUTCOMES = ("success", "failure", "timeout", "aborted")
# Same constant-dimension rule as the policy's normalizer: a dim whose range is below this is
# mapped with unit scale rather than blown up.
RANGE_EPS = 1e-4
AGGREGATE_KEYS = ("episodes", "sr", "atr_s", "con", "con_pos_m", "isj", "collisions", "starvation", "stale")


# ----------------------------------------------------------------------------- SR / ATR
def success_rate(outcomes: Sequence) -> float:
    """Fraction of rollouts that succeeded.

    ``outcomes``: outcome strings (``"success"`` counts) or booleans. Empty -> ValueError.
    """
    outs = list(outcomes)
    if not outs:
        raise ValueError("outcomes: empty; SR needs at least one rollout")
    ok = []
    for o in outs:
        if isinstance(o, (bool, np.bool_)):
            ok.append(bool(o))
        elif isinstance(o, str):
            if o not in OUTCOMES:
                raise ValueError(f"outcomes: unknown outcome {o!r} (expected one of {OUTCOMES})")
            ok.append(o == "success")
        else:
            raise ValueError(f"outcomes: expected str or bool entries, got {type(o).__name__}")
    return float(np.mean(ok))


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate ``successes / n`` (what reports beside SR).

    Chosen over the normal approximation because it stays inside [0, 1] and is honest at 0/n and
    n/n, where the rates of these studies often sit. Raises ValueError for n < 1."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n and n >= 1, got {successes}/{n}")
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def average_time(times_s: Sequence[float], successes: Sequence[bool]) -> float:
    """ATR: mean of ``times_s`` over the rollouts where ``successes`` is true; NaN if none."""
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    s = np.asarray(successes, dtype=bool).reshape(-1)
    if t.shape != s.shape:
        raise ValueError(f"times_s and successes: lengths differ ({t.size} vs {s.size})")
    if not np.all(np.isfinite(t[s])):
        raise ValueError("times_s: non-finite duration of a successful rollout")
    if not s.any():
        return float("nan")
    return float(t[s].mean())


# ----------------------------------------------------------------------------- CON
def _check_blocks(committed, new) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(committed, dtype=np.float64)
    n = np.asarray(new, dtype=np.float64)
    if c.ndim == 2:
        c = c[None]
    if n.ndim == 2:
        n = n[None]
    if c.ndim != 3:
        raise ValueError(f"committed: expected shape (B, T_f, D), got {np.asarray(committed).shape}")
    if n.shape != c.shape:
        raise ValueError(f"new: shape {n.shape} differs from committed {c.shape}")
    return c, n


def _normalizing_factor(scale, dim: int) -> np.ndarray:
    """Per-dim factor f with x_n = f * x + offset (differences only need f)."""
    if len(scale) != 2:
        raise ValueError("scale: expected a (lo, hi) pair of per-dim arrays")
    lo = np.asarray(scale[0], dtype=np.float64).reshape(-1)
    hi = np.asarray(scale[1], dtype=np.float64).reshape(-1)
    if lo.shape != (dim,) or hi.shape != (dim,):
        raise ValueError(f"scale: lo and hi must have shape ({dim},), got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("scale: non-finite lo/hi")
    rng = hi - lo
    if np.any(rng < 0):
        raise ValueError("scale: hi < lo in some dimension")
    const = rng < RANGE_EPS
    return np.where(const, 1.0, 2.0 / np.where(const, 1.0, rng))


def _boundary_norms(c: np.ndarray, n: np.ndarray, reduce: str) -> np.ndarray:
    d = c - n
    if reduce == "frobenius":
        return np.sqrt(np.sum(d * d, axis=(1, 2)))
    if reduce == "step_mean":
        return np.linalg.norm(d, axis=2).mean(axis=1)
    raise ValueError(f"reduce: expected 'frobenius' or 'step_mean', got {reduce!r}")


def con(committed, new, scale=None, mask=None, reduce: str = "frobenius") -> float:
    """CON: mean over chunk boundaries of ``||A^c_t - A_t[0:T_f]||``.

    ``committed``, ``new``: (B, T_f, D) (or one (T_f, D) block). A boundary whose committed block
    holds any NaN (nothing committed, e.g. the first chunk of an episode) is skipped; so is one
    where ``mask`` (B,) bool is false. ``new`` must be finite.
    ``scale``: optional (lo, hi) per-dim arrays of the action normalizer; when given, both blocks
    are mapped to [-1, 1] as the normalizer does (constant dims get unit scale) before the norm.
    ``reduce``: ``"frobenius"`` (default; norm of the whole block) or ``"step_mean"`` (mean over
    the T_f steps of the per-step L2 norm).
    Returns NaN when no boundary qualifies.
    """
    c, n = _check_blocks(committed, new)
    if not np.all(np.isfinite(n)):
        raise ValueError("new: non-finite action in a new chunk")
    keep = np.all(np.isfinite(c), axis=(1, 2))
    if mask is not None:
        m = np.asarray(mask, dtype=bool).reshape(-1)
        if m.shape != (c.shape[0],):
            raise ValueError(f"mask: expected shape ({c.shape[0]},), got {m.shape}")
        keep &= m
    if scale is not None:
        f = _normalizing_factor(scale, c.shape[2])
        c, n = c * f, n * f
    if not keep.any():
        return float("nan")
    return float(_boundary_norms(c[keep], n[keep], reduce).mean())


def con_pos(committed, new, mask=None, reduce: str = "frobenius") -> float:
    """CON on the position dims (0:3) only, in metres (no normalization)."""
    c, n = _check_blocks(committed, new)
    if c.shape[2] < 3:
        raise ValueError(f"committed: needs at least 3 action dims for position, got {c.shape[2]}")
    return con(c[..., :3], n[..., :3], scale=None, mask=mask, reduce=reduce)


# ----------------------------------------------------------------------------- ISJ
def isj(positions, dt: float | None = None, t=None) -> float:
    """ISJ = ∫||d³p/dt³||² dt by finite differences.

    ``positions``: (M, k) samples (or (M,) for one axis), either at a fixed period ``dt`` (s) or
    at the times ``t`` (M,) (s, finite and strictly increasing); give exactly one of the two.
    Uniform: ``j_i = (p[i+3] - 3 p[i+2] + 3 p[i+1] - p[i]) / dt³`` and ISJ = Σ ||j_i||² dt.
    Times: ``j_i = 6 p[t_i, .., t_i+3]`` (third divided difference) and ISJ = Σ ||j_i||² (t_i+2 -
    t_i+1), which is the uniform formula when the times are ``dt`` apart. i = 0..M-4 (interior
    only, no padding). Fewer than 4 samples: 0.0 (no jerk can be measured).
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim == 1:
        p = p[:, None]
    if p.ndim != 2:
        raise ValueError(f"positions: expected shape (M, k), got {p.shape}")
    if (dt is None) == (t is None):
        raise ValueError("isj: give either dt (a fixed period) or t (the sample times), not both or neither")
    if dt is not None and not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a positive finite number, got {dt!r}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions: non-finite sample")
    if t is not None:
        tt = np.asarray(t, dtype=np.float64)
        if tt.shape != (p.shape[0],):
            raise ValueError(f"t: expected shape ({p.shape[0]},) to match positions, got {tt.shape}")
        if not np.all(np.isfinite(tt)):
            raise ValueError("t: non-finite sample time")
        if np.any(np.diff(tt) <= 0):
            raise ValueError("t: sample times must be strictly increasing")
    if p.shape[0] < 4:
        return 0.0
    if t is None:
        j = np.diff(p, n=3, axis=0) / dt**3
        return float(np.sum(j * j) * dt)
    d1 = np.diff(p, axis=0) / np.diff(tt)[:, None]
    d2 = np.diff(d1, axis=0) / (tt[2:] - tt[:-2])[:, None]
    j = 6.0 * np.diff(d2, axis=0) / (tt[3:] - tt[:-3])[:, None]
    return float(np.sum(np.sum(j * j, axis=1) * np.diff(tt)[1:-1]))


def _log_times(raw, m: int) -> tuple[np.ndarray | None, np.ndarray]:
    """The command times of an episode log (``EpisodeLog.t``), for the jerk metrics.

    Returns (t, keep): ``t`` the kept samples' times (None when the log has no times: an old
    log, the caller falls back to the control period) and ``keep`` (m,) bool, the log rows to
    use. A row whose time is non-finite, or not after the last kept one, is left out: its command
    is real but its time is not, and one bad stamp must not void the episode's metric. Times of
    another length than the log's ``m`` rows are a ValueError.
    """
    if raw is None or np.asarray(raw).size == 0:
        return None, np.ones(m, dtype=bool)
    t = np.asarray(raw, dtype=np.float64).reshape(-1)
    if t.size != m:
        raise ValueError(f"npz: log_t has {t.size} samples, log_cmd {m}")
    finite = np.isfinite(t)
    # the last kept time is the running maximum of the finite times before each row
    before = np.maximum.accumulate(np.r_[-np.inf, np.where(finite, t, -np.inf)[:-1]])
    keep = finite & (t > before)
    return t[keep], keep


def path_shape(positions, stride: int = 10, min_move: float = 0.005, align_cos: float = 0.95) -> dict:
    """Length and axis alignment of a path (the long-range study's keyboard style).

    ``positions``: (M, 3) samples. The path is cut into displacements ``stride`` samples apart;
    those shorter than ``min_move`` (m) are pauses and count for neither figure. A displacement is
    axis-aligned when one coordinate carries at least ``align_cos`` of its length (within ~18°
    of an axis for 0.95). Returns ``length_m`` (sum of the moving displacements) and
    ``aligned_frac`` (their length-weighted aligned share; NaN for a path that never moves).
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions: expected shape (M, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions: non-finite sample")
    if stride < 1 or not (0 < align_cos <= 1) or min_move < 0:
        raise ValueError("stride must be >= 1, align_cos in (0, 1], min_move >= 0")
    d = np.diff(p[::stride], axis=0)
    n = np.linalg.norm(d, axis=1)
    moving = n >= max(min_move, 1e-12)
    if not np.any(moving):
        return {"length_m": 0.0, "aligned_frac": float("nan")}
    aligned = np.max(np.abs(d[moving]), axis=1) >= align_cos * n[moving]
    return {"length_m": float(n[moving].sum()), "aligned_frac": float(n[moving][aligned].sum() / n[moving].sum())}


# ----------------------------------------------------------------------------- δ, latency
def delta_histogram(deltas, max_delta: int) -> np.ndarray:
    """Counts of δ (int steps): entry k = #(δ == k) for k < max_delta, entry max_delta = #(δ >= max_delta).

    Returns an int64 array of length ``max_delta + 1``. Negative or non-integer δ -> ValueError.
    """
    if not isinstance(max_delta, (int, np.integer)) or max_delta < 0:
        raise ValueError(f"max_delta: must be a non-negative int, got {max_delta!r}")
    d = np.asarray(deltas, dtype=np.float64).reshape(-1)
    if d.size and (not np.all(np.isfinite(d)) or np.any(d != np.round(d))):
        raise ValueError("deltas: must be integers (steps)")
    if np.any(d < 0):
        raise ValueError("deltas: negative δ")
    return np.bincount(np.minimum(d.astype(np.int64), max_delta), minlength=max_delta + 1).astype(np.int64)


def latency_percentiles(values, qs: Iterable[float] = (50, 90, 95, 99)) -> dict:
    """Summary of a latency sample: ``{"n", "mean", "max", "p50", ...}`` (same unit as the input).

    Non-finite values -> ValueError. An empty sample gives n = 0 and NaN statistics.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(v)):
        raise ValueError("values: non-finite latency")
    qs = [float(q) for q in qs]
    if any(not 0 <= q <= 100 for q in qs):
        raise ValueError(f"qs: percentiles must lie in [0, 100], got {qs}")
    out: dict = {"n": int(v.size)}
    nan = float("nan")
    out["mean"] = float(v.mean()) if v.size else nan
    out["max"] = float(v.max()) if v.size else nan
    for q in qs:
        key = f"p{q:g}".replace(".", "_")
        out[key] = float(np.percentile(v, q)) if v.size else nan
    return out


def action_scale_from_normalizer(params: dict) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) from an affine normalizer entry ``{"scale": [...], "offset": [...]}``.

    The policy's checkpoint stores x_n = x * scale + offset (min-max to [-1, 1]); lo/hi are the
    points that map to -1 / +1, so :func:`con` reproduces the same per-dim factor (including the
    unit scale of constant dims).
    """
    try:
        s = np.asarray(params["scale"], dtype=np.float64).reshape(-1)
        o = np.asarray(params["offset"], dtype=np.float64).reshape(-1)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"params: expected a dict with 'scale' and 'offset' ({exc})") from None
    if s.shape != o.shape or np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise ValueError("params: scale must be positive, finite, and the same length as offset")
    return (-1.0 - o) / s, (1.0 - o) / s


# ----------------------------------------------------------------------------- per episode
def _str_array(a) -> list[str]:
    a = np.asarray(a)
    return [str(x) for x in a.reshape(-1)] if a.size else []


def episode_metrics(
    log: "EpisodeLog | dict", summary: dict, scale=None, dt_control: float | None = 0.01, dt_action: float = 0.1
) -> dict:
    """Metrics of one rollout from its log (an :class:`EpisodeLog`, or its on-disk arrays) and
    summary (``summary``).

    ``scale``: the action normalizer's (lo, hi) for CON on normalized actions; without it CON is
    on raw actions (``con_space`` says which). The jerk metrics use the log's command times
    ``log_t`` (see :func:`isj`); rows with a non-finite time, or one not after the previous kept
    time, are left out of them (counted in ``isj_dropped``; NaN jerk metrics where fewer than
    four rows are left of a longer log). ``dt_control``: the control period
    (s), used only for a log without ``log_t`` (old logs: samples taken one period apart); None
    there is a ValueError. ``dt_action``: the action period (s), for ``isj_action`` on a log
    without ``log_step``; the old-log fallback also takes its samples ``dt_action`` apart.
    Keys: episode, seed, task, outcome, success, time_s, con, con_pos_m, con_space, isj (on the
    commanded position ``log_cmd[:, :3]`` at the control rate), isj_action (the first command of
    each action step, by ``log_step``, else every ``dt_action / dt_control``-th: the scale of
    action-level ISJ, which does not see the per-tick limiting the control-rate figure is
    dominated by), isj_ee (on the measured ``log_ee_pos``, at the same times), isj_dropped,
    collisions, starvation, stale, chunks, n_boundaries, n_con (boundaries CON averaged over),
    sources (counts of accepted chunks per source), collisions_by_body, collisions_by_source
    (contact onsets by the source of the chunk driving the tick they began at, where the summary
    has ``contact_onsets``), deltas (δ of every boundary), stale_deltas.
    """
    for k in ("outcome", "time_s"):
        if k not in summary:
            raise ValueError(f"summary: missing key {k!r}")
    log = as_episode_log(log)
    outcome = str(summary["outcome"])
    if outcome not in OUTCOMES:
        raise ValueError(f"summary: unknown outcome {outcome!r}")
    cmd = np.asarray(log.cmd, dtype=np.float64)
    if cmd.ndim != 2 or cmd.shape[1] < 3:
        raise ValueError(f"npz: log_cmd must be (M, D>=3), got {cmd.shape}")
    t, keep = _log_times(log.t, cmd.shape[0])
    if t is None and dt_control is None:
        raise ValueError("dt_control: None needs the log's times (log_t), and this log has none")
    ee = np.zeros((0, 3)) if log.ee_pos is None else np.asarray(log.ee_pos, dtype=np.float64)
    if t is not None and ee.size and ee.shape[0] != cmd.shape[0]:
        raise ValueError(f"npz: log_ee_pos has {ee.shape[0]} rows, log_cmd {cmd.shape[0]}")
    jerk = _jerk_metrics(cmd, ee, log.step, t, keep, dt_control, dt_action)
    committed = np.asarray(log.committed, dtype=np.float64)
    new = np.asarray(log.new, dtype=np.float64)
    accepted = np.asarray(log.accepted, dtype=bool).reshape(-1)
    deltas = np.asarray(log.delta).reshape(-1).astype(np.int64)
    B = accepted.size
    if deltas.size != B or committed.shape[0] != B or new.shape[0] != B:
        raise ValueError("npz: boundary arrays (b_*) have different lengths")
    sources = _str_array(np.array([], dtype=str) if log.source is None else log.source)
    if sources and len(sources) != B:
        raise ValueError("npz: b_source length differs from the other boundary arrays")
    if B:
        c_all = con(committed, new, scale=scale, mask=accepted)
        c_pos = con_pos(committed, new, mask=accepted)
        n_con = int(np.sum(accepted & np.all(np.isfinite(committed), axis=(1, 2))))
    else:
        c_all = c_pos = float("nan")
        n_con = 0
    src_counts = Counter(s for s, a in zip(sources, accepted) if a) if sources else Counter()
    by_source = _onsets_by_source(log, sources, accepted, summary.get("contact_onsets"))
    return {
        "episode": int(summary.get("episode", -1)),
        "seed": int(summary.get("seed", -1)),
        "task": str(summary.get("task", "")),
        "outcome": outcome,
        "success": outcome == "success",
        "time_s": float(summary["time_s"]),
        "con": c_all,
        "con_pos_m": c_pos,
        "con_space": "normalized" if scale is not None else "raw",
        **jerk,
        "collisions": float(summary.get("collisions", 0.0)),
        "collisions_by_body": {
            k[len("collisions_") :]: float(v) for k, v in sorted(summary.items()) if k.startswith("collisions_")
        },
        "collisions_by_source": by_source,
        "starvation": float(summary.get("starvation", 0.0)),
        "stale": float(summary.get("stale", int(np.sum(~accepted)))),
        "chunks": float(summary.get("chunks", int(np.sum(accepted)))),
        "n_boundaries": int(B),
        "n_con": n_con,
        "sources": dict(sorted(src_counts.items())),
        "deltas": deltas.tolist(),
        "stale_deltas": deltas[~accepted].tolist(),
    }


def _onsets_by_source(log: "EpisodeLog", sources: list[str], accepted: np.ndarray, onsets) -> dict[str, float]:
    """Contact onsets (the summary's ``contact_onsets``: [control tick, body] pairs) counted by
    the source of the chunk that drove the tick each began at: the planner's ``source`` of that
    chunk's boundary, ``hold`` where no chunk drove, ``unknown`` where the log cannot tell (a
    tick beyond it, an old log without chunks or sources)."""
    if not onsets or not isinstance(onsets, (list, tuple)):
        return {}
    chunk = None if log.chunk is None else np.asarray(log.chunk).reshape(-1)
    rids = [] if log.request_id is None else np.asarray(log.request_id).reshape(-1).tolist()
    src_of = {int(r): s for r, s, a in zip(rids, sources, accepted) if a}
    out: Counter = Counter()
    for item in onsets:
        try:
            k = int(item[0])
        except (TypeError, ValueError, IndexError):
            continue
        if chunk is None or not 0 <= k < chunk.size:
            out["unknown"] += 1
        elif int(chunk[k]) < 0:
            out["hold"] += 1
        else:
            out[src_of.get(int(chunk[k]), "unknown") or "unknown"] += 1
    return {k: float(v) for k, v in sorted(out.items())}


def _jerk_metrics(cmd: np.ndarray, ee: np.ndarray, step, t, keep: np.ndarray, dt_control, dt_action: float) -> dict:
    """isj, isj_action, isj_ee and isj_dropped of one log (see :func:`episode_metrics`)."""
    if t is None:  # old log: one sample per control period
        stride = max(1, round(dt_action / dt_control))
        return {
            "isj": isj(cmd[:, :3], dt_control),
            "isj_action": isj(cmd[::stride, :3], dt_action),
            "isj_ee": isj(ee, dt_control) if ee.size else 0.0,
            "isj_dropped": 0,
        }
    dropped = int(keep.size - keep.sum())
    if keep.size >= 4 > keep.size - dropped:  # a log long enough to measure, without usable times
        return {"isj": float("nan"), "isj_action": float("nan"), "isj_ee": float("nan"), "isj_dropped": dropped}
    c = cmd[keep, :3]
    st = None if step is None else np.asarray(step).reshape(-1)
    if st is not None and st.size == keep.size:
        st = st[keep]
        first = np.ones(st.size, dtype=bool)
        first[1:] = st[1:] != st[:-1]  # the first command run in each action step
    else:  # no step index: every (dt_action / period)-th command, the period estimated if not given
        period = dt_control if dt_control is not None else (float(np.median(np.diff(t))) if t.size > 1 else dt_action)
        first = np.zeros(c.shape[0], dtype=bool)
        first[:: max(1, round(dt_action / period))] = True
    return {
        "isj": isj(c, t=t),
        "isj_action": isj(c[first], t=t[first]),
        "isj_ee": isj(ee[keep], t=t) if ee.size else 0.0,
        "isj_dropped": dropped,
    }


def _mean_finite(values) -> float:
    v = np.asarray([x for x in values], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def aggregate(episodes: Sequence[dict], max_delta: int = 16) -> dict:
    """Run-level metrics from :func:`episode_metrics` dicts.

    Keys (exactly, for tables): episodes, sr, atr_s, con, con_pos_m, isj, collisions, starvation,
    stale. con / con_pos_m / isj are means over all rollouts with a defined value; collisions,
    starvation and stale are totals over the run. Extra keys: con_success, con_pos_m_success,
    isj_success (means over successful rollouts), sr_ci95 (Wilson 95 % interval of sr), isj_ee, outcomes (counts), con_space,
    boundaries, sources (accepted chunks per source), collisions_by_body (contact onsets per arm
    body, where the robot counts them), collisions_by_source (the same by the source of the chunk
    that drove the tick of each onset), delta_hist (see :func:`delta_histogram`,
    last bin = ``>= max_delta``), delta_max_bin, delta_mean.
    """
    eps = list(episodes)
    if not eps:
        raise ValueError("episodes: empty")
    succ = [bool(e["success"]) for e in eps]
    good = [e for e in eps if e["success"]]
    deltas = [d for e in eps for d in e.get("deltas", [])]
    sources: Counter = Counter()
    by_body: Counter = Counter()
    by_source: Counter = Counter()
    for e in eps:
        sources.update(e.get("sources", {}))
        by_body.update(e.get("collisions_by_body", {}))
        by_source.update(e.get("collisions_by_source", {}))
    spaces = sorted({e.get("con_space", "raw") for e in eps})
    out = {
        "episodes": len(eps),
        "sr": success_rate(succ),
        "sr_ci95": list(wilson_interval(sum(succ), len(succ))),
        "atr_s": average_time([e["time_s"] for e in eps], succ),
        "con": _mean_finite(e["con"] for e in eps),
        "con_pos_m": _mean_finite(e["con_pos_m"] for e in eps),
        "isj": _mean_finite(e["isj"] for e in eps),
        "collisions": float(sum(e["collisions"] for e in eps)),
        "starvation": float(sum(e["starvation"] for e in eps)),
        "stale": float(sum(e["stale"] for e in eps)),
        # extras
        "con_success": _mean_finite(e["con"] for e in good),
        "con_pos_m_success": _mean_finite(e["con_pos_m"] for e in good),
        "isj_success": _mean_finite(e["isj"] for e in good),
        "isj_action": _mean_finite(e.get("isj_action", float("nan")) for e in eps),
        "isj_ee": _mean_finite(e.get("isj_ee", float("nan")) for e in eps),
        "outcomes": {o: sum(e["outcome"] == o for e in eps) for o in OUTCOMES},
        "con_space": spaces[0] if len(spaces) == 1 else "mixed",
        "boundaries": int(sum(e.get("n_boundaries", 0) for e in eps)),
        "sources": dict(sorted(sources.items())),
        "collisions_by_body": dict(sorted(by_body.items())),
        "collisions_by_source": dict(sorted(by_source.items())),
        "delta_hist": delta_histogram(deltas, max_delta).tolist(),
        "delta_max_bin": int(max_delta),
        "delta_mean": float(np.mean(deltas)) if deltas else float("nan"),
    }
    return out


# ----------------------------------------------------------------------------- files
_EP_RE = re.compile(r"^episode_(\d+)\.npz$")


def load_episode(run_dir, episode: int) -> tuple[EpisodeLog, dict]:
    """Read ``episode_NNNN.npz`` and ``episode_NNNN.json`` from ``run_dir``: (log, summary)."""
    npz_path, js_path = episode_paths(run_dir, episode)
    if not js_path.is_file():
        raise ValueError(f"episode: no {js_path}")
    return EpisodeLog.load(npz_path), json.loads(js_path.read_text())


def load_run(run_dir) -> list[tuple[EpisodeLog, dict]]:
    """All episodes of a run directory, sorted by episode number: a list of (log, summary)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ValueError(f"run_dir: not a directory: {d}")
    eps = sorted(int(m.group(1)) for p in d.iterdir() if (m := _EP_RE.match(p.name)))
    return [load_episode(d, e) for e in eps]


def parse_obstacles(log) -> list[dict]:
    """The obstacle list of an episode log (``[]`` when the log has none)."""
    return list(as_episode_log(log).obstacles)
