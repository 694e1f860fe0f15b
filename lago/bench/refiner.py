"""Refiner benchmark: MINCO refine time and bound satisfaction on demonstration-like chunks.

Each chunk is a window of consecutive actions with Gaussian noise added, as a policy would
produce them: as many keypoints as the deployed refiner refines (its ``keypoints``, at most the
T_p − splice_lead actions left from the splice step: 15 with the shipped stack). Its start state
(p, v, a) is taken from the clean actions by backward finite differences at the window's first
step, playing the part of the committed trajectory. The refiner is the deployed one: time mode,
waypoint weight, λ_T, limits and workspace come from the stack file's ``services.refiner.params``
through the function the refiner service uses (``services.refiner.server.refine_params``);
``--config``, ``--param refiner.KEY=VALUE``, ``--time-mode`` and ``--waypoint-weight`` select
others (``--time-mode all`` runs the three modes interleaved on the same chunks, so their times
compare). The benchmark reports refine time percentiles and the fraction of refined
trajectories within all bounds (box, gripper range, per-axis v/a limits, checked densely); the
JSON output lists the parameters under ``config``.

Without ``--dataset`` the chunks come from synthetic pick-and-place motions: minimum-jerk
segments between random waypoints in the workspace, with grasp/release pauses and gripper
steps, sampled at Δt. With ``--dataset PATH`` windows are drawn from ``data/action`` of a zarr
dataset in the project's layout (within episodes, per ``meta/episode_ends``).

Usage: ``lago bench refiner [--chunks 200] [--seed 0] [--dataset PATH] [--time-mode MODE|all] [--config FILE]
[--param refiner.KEY=VALUE] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from common.config import DEFAULT_TIMING
from common.geometry import matrix_to_rot6d
from services.refiner.optimize import RefineParams, refine
from services.refiner.server import RefinerParams, refine_params

__all__ = ["make_demo", "make_windows", "windows_from_dataset", "run", "compare_modes", "deployed_params", "main"]

TIME_MODES = ("fixed", "fixed_total", "free")
#: the refiner params model's default (a stack file may set another: see deployed_params)
SERVICE_TIME_MODE = RefinerParams.model_fields["time_mode"].default

T_A = 8  # keypoints per chunk in the library functions' default (the deployed count: deployed_params)
HISTORY = 2  # preceding steps used for the start state's finite differences
WINDOW = HISTORY + T_A
POS_SIGMA = 0.002  # m
ROT_SIGMA = 0.005  # rot6d units
DEMO_LO = np.array([0.32, -0.35, 0.05])
DEMO_HI = np.array([0.72, 0.35, 0.45])


def _min_jerk(p0: np.ndarray, p1: np.ndarray, n_steps: int) -> np.ndarray:
    """n_steps samples (excluding p0, including p1) of a rest-to-rest minimum-jerk segment."""
    u = np.arange(1, n_steps + 1) / n_steps
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    return p0 + s[:, None] * (p1 - p0)


def _yaw_rot6d(yaw: np.ndarray) -> np.ndarray:
    """Top-down gripper (z axis pointing down) rotated by yaw about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros(yaw.shape + (3, 3))
    r[..., 0, 0], r[..., 0, 1] = c, s
    r[..., 1, 0], r[..., 1, 1] = s, -c
    r[..., 2, 2] = -1.0
    return matrix_to_rot6d(r)


def make_demo(rng: np.random.Generator, dt: float = DEFAULT_TIMING.dt) -> np.ndarray:
    """One synthetic pick-and-place demonstration, actions (N, 10) at Δt."""
    lo, hi = DEMO_LO, DEMO_HI
    start = rng.uniform(lo, hi)
    pick = rng.uniform(lo, hi)
    place = rng.uniform(lo, hi)
    pick[2] = rng.uniform(0.04, 0.06)
    place[2] = rng.uniform(0.05, 0.08)
    lift = rng.uniform(0.12, 0.25)
    above_pick = pick + [0, 0, lift]
    above_place = place + [0, 0, lift]
    route = [start, above_pick, pick, pick, above_pick, above_place, place, place, above_place]
    grip = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]  # gripper value held on arrival
    yaws = [rng.uniform(-0.5, 0.5)]
    yaw_pick = rng.uniform(-1.2, 1.2)
    yaw_place = rng.uniform(-1.2, 1.2)
    yaws += [yaw_pick] * 4 + [yaw_place] * 4
    pos = [start[None]]
    rot = [np.array([yaws[0]])]
    g = [np.array([1.0])]
    for i in range(1, len(route)):
        dist = float(np.linalg.norm(route[i] - route[i - 1]))
        if dist < 1e-9:  # grasp or release: pause while the gripper moves
            n = int(rng.integers(3, 7))
            seg = np.repeat(route[i][None], n, axis=0)
        else:
            speed = rng.uniform(0.10, 0.25)  # mean speed; min-jerk peak is 1.875x
            n = max(3, int(np.ceil(dist / speed / dt)))
            seg = _min_jerk(route[i - 1], route[i], n)
        pos.append(seg)
        u = np.arange(1, n + 1) / n
        s = 10 * u**3 - 15 * u**4 + 6 * u**5
        rot.append(yaws[i - 1] + s * (yaws[i] - yaws[i - 1]))
        g.append(np.full(n, grip[i]))
    p = np.concatenate(pos)
    yaw = np.concatenate(rot)
    gr = np.concatenate(g)
    return np.concatenate([p, _yaw_rot6d(yaw), gr[:, None]], axis=1)


def deployed_params(cfg=None) -> tuple[RefinerParams, RefineParams, int]:
    """(the service's RefinerParams, the RefineParams it refines with, keypoints per chunk) of the
    stack config ``cfg`` (default: the one the service loads), built as the refiner builds them."""
    from common.config import load_config
    from lago.bench.deployed import service_params

    cfg = cfg if cfg is not None else load_config()
    p = service_params(cfg, "refiner", RefinerParams)
    # the service refines p.keypoints actions from the splice step, which is at least splice_lead
    # steps into the T_p-step chunk
    keypoints = max(2, min(p.keypoints, cfg.timing.T_p - cfg.timing.splice_lead))
    return p, refine_params(cfg, p), keypoints


def make_windows(n: int, seed: int = 0, keypoints: int = T_A) -> np.ndarray:
    """``n`` clean windows (n, 2 + keypoints, 10) from synthetic demonstrations."""
    rng = np.random.default_rng(seed)
    window = HISTORY + keypoints
    out = []
    while len(out) < n:
        demo = make_demo(rng)
        if demo.shape[0] < window:
            continue
        n_win = max(1, demo.shape[0] // window)
        for _ in range(n_win):
            s = int(rng.integers(0, demo.shape[0] - window + 1))
            out.append(demo[s : s + window])
            if len(out) == n:
                break
    return np.stack(out)


def windows_from_dataset(path: str, n: int, seed: int = 0, keypoints: int = T_A) -> np.ndarray:
    """``n`` windows (n, 2 + keypoints, 10) of consecutive actions from a zarr dataset."""
    import zarr

    window = HISTORY + keypoints
    root = zarr.open_group(path, mode="r")
    actions = np.asarray(root["data/action"][:], dtype=np.float64)
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    valid = [(s, e) for s, e in zip(starts, ends) if e - s >= window]
    if not valid:
        raise ValueError(f"dataset: no episode in {path} has {window} steps")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s, e = valid[int(rng.integers(len(valid)))]
        k = int(rng.integers(s, e - window + 1))
        out.append(actions[k : k + window])
    return np.stack(out)


def _chunk_problem(window: np.ndarray, rng: np.random.Generator):
    """Noisy keypoints (8, D) and the clean start state (3, D) of one window."""
    start = np.stack(
        [
            window[HISTORY],
            window[HISTORY] - window[HISTORY - 1],
            window[HISTORY] - 2 * window[HISTORY - 1] + window[HISTORY - 2],
        ]
    )
    kp = window[HISTORY:].copy()
    d = kp.shape[1]
    sig = np.zeros(d)
    sig[: min(3, d)] = POS_SIGMA
    if d >= 9:
        sig[3:9] = ROT_SIGMA
    kp += rng.normal(size=kp.shape) * sig
    if d == 10:
        # The gripper is a command in [0, 1]; the policy's output is clipped to its range.
        start[:, 9] = [window[HISTORY, 9], 0.0, 0.0]
        kp[:, 9] = np.clip(kp[:, 9] + rng.normal(size=kp.shape[0]) * 0.01, 0.0, 1.0)
    return kp, start


def run(
    chunks: np.ndarray | None = None,
    n: int = 200,
    seed: int = 0,
    params: RefineParams | None = None,
    progress: bool = False,
) -> dict:
    """Refine ``n`` chunks; returns ``p50_ms``, ``p95_ms``, ``bounds_ok_rate`` (plus ``_``-prefixed extras).

    ``chunks``: optional (M, 2 + K, D) windows of consecutive clean actions (two history steps
    for the start state, then the K keypoints refined); noise is added here. Default: synthetic
    pick-and-place windows of the deployed refiner's keypoint count. ``params``: default the
    deployed refiner's (:func:`deployed_params`).
    """
    if chunks is None or params is None:
        _, deployed, keypoints = deployed_params()
        params = params or deployed
        if chunks is None:
            chunks = make_windows(n, seed, keypoints)
    chunks = np.asarray(chunks, dtype=np.float64)
    if chunks.ndim != 3 or chunks.shape[1] < HISTORY + 2:
        raise ValueError(f"chunks: expected shape (M, {HISTORY} + keypoints >= 2, D), got {chunks.shape}")
    rng = np.random.default_rng(seed + 1)
    problems = [_chunk_problem(w, rng) for w in chunks]
    refine(*problems[0], params=params)  # warm caches and imports outside the timing
    times, cpu, ok, iters, durs, reasons = [], [], [], [], [], {}
    it = problems
    if progress:
        from tqdm import tqdm

        it = tqdm(problems, desc="refine", file=sys.stderr)
    for kp, start in it:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        traj, res = refine(kp, start, params=params)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        ok.append(res.bounds_ok)
        iters.append(res.iterations)
        durs.append(traj.duration)
        if not res.bounds_ok:
            key = res.reason.split(":")[0][:60]
            reasons[key] = reasons.get(key, 0) + 1
    ms = np.array(times) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "bounds_ok_rate": float(np.mean(ok)),
        "_max_ms": float(ms.max()),
        # CPU time of the refining thread: what the wall figures are when no other process
        # competes for the core.
        "_cpu_p50_ms": float(np.percentile(np.array(cpu) * 1e3, 50)),
        "_cpu_p95_ms": float(np.percentile(np.array(cpu) * 1e3, 95)),
        "_mean_iterations": float(np.mean(iters)),
        "_mean_duration_steps": float(np.mean(durs)),
        "_n": int(len(ms)),
        "_ms": ms,
        "_failures": reasons,
    }


def compare_modes(
    chunks: np.ndarray,
    seed: int = 0,
    modes: tuple[str, ...] = TIME_MODES,
    rounds: int = 5,
    waypoint_weight: float | None = None,
    base: RefineParams | None = None,
) -> dict[str, dict]:
    """Every mode on the same chunks, in ``rounds`` interleaved slices so that a noisy neighbour
    on the machine slows all of them alike; returns :func:`run`'s figures per mode. ``base``: the
    other parameters (default: the deployed refiner's), with ``waypoint_weight``."""
    base = base if base is not None else deployed_params()[1]
    chunks = np.asarray(chunks, dtype=np.float64)
    slices = np.array_split(np.arange(len(chunks)), min(rounds, len(chunks)))
    parts: dict[str, list[dict]] = {m: [] for m in modes}
    for i, idx in enumerate(slices):
        for m in modes:
            prm = dataclasses.replace(base, time_mode=m, waypoint_weight=waypoint_weight)
            parts[m].append(run(chunks[idx], n=len(idx), seed=seed + i, params=prm))
    out = {}
    for m, rs in parts.items():
        ms = np.concatenate([r["_ms"] for r in rs])
        n = np.array([r["_n"] for r in rs])
        out[m] = {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95)), "_n": int(n.sum())}
        for key in ("bounds_ok_rate", "_mean_iterations", "_mean_duration_steps"):  # slice means, weighted by size
            out[m][key] = float(np.average([r[key] for r in rs], weights=n))
    return out


def main(argv: list[str] | None = None) -> int:
    from lago.bench.deployed import add_config_args, config_source, describe, stack_from_args

    ap = argparse.ArgumentParser(prog="lago bench refiner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunks", type=int, default=200, help="number of chunks (default 200)")
    ap.add_argument("--seed", type=int, default=0, help="seed for chunks and noise (default 0)")
    ap.add_argument(
        "--dataset", type=str, default=None, help="zarr dataset to draw action windows from (default: synthetic demos)"
    )
    ap.add_argument(
        "--time-mode",
        default=None,
        choices=[*TIME_MODES, "all"],
        help="MINCO time handling (default: the stack's refiner time_mode); "
        "'all' compares the three on the same chunks",
    )
    ap.add_argument(
        "--waypoint-weight",
        type=float,
        default=None,
        help="soft waypoint weight (default: the stack's refiner waypoint_weight); 0: hard waypoints",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    add_config_args(ap, "refiner")
    args = ap.parse_args(argv)
    if args.chunks < 1:
        ap.error("--chunks must be >= 1")
    try:
        p, params, keypoints = deployed_params(stack_from_args(args))
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago bench refiner: {exc}", file=sys.stderr)
        return 2
    if p.mode != "minco":
        print(
            f"lago bench refiner: the stack's refiner runs mode {p.mode!r} (no refinement to time); "
            "pass --param refiner.mode=minco",
            file=sys.stderr,
        )
        return 2
    if args.waypoint_weight is not None:
        params = dataclasses.replace(params, waypoint_weight=args.waypoint_weight if args.waypoint_weight > 0 else None)
    if args.time_mode not in (None, "all"):
        params = dataclasses.replace(params, time_mode=args.time_mode)
    ww = params.waypoint_weight
    chunks = windows_from_dataset(args.dataset, args.chunks, args.seed, keypoints) if args.dataset else None
    if chunks is None:
        chunks = make_windows(args.chunks, args.seed, keypoints)
    config = {
        "stack": config_source(args),
        "refiner": describe(p),
        "keypoints": keypoints,
        "refine": {
            k: describe(getattr(params, k))
            for k in ("time_mode", "waypoint_weight", "lambda_time", "dt", "vel_max", "acc_max", "pos_lo", "pos_hi")
        },
    }
    if args.time_mode == "all":
        res = compare_modes(chunks, seed=args.seed, waypoint_weight=ww, base=params)
        if args.json:
            out = {m: {k: r[k] for k in ("p50_ms", "p95_ms", "bounds_ok_rate")} for m, r in res.items()}
            print(json.dumps({**out, "config": config}))
            return 0
        print(
            f"keypoints: {keypoints}, waypoints: {'hard' if ww is None else f'soft, w = {ww:g}'} (from {config['stack']})"
        )
        print(f"{'time_mode':<13}{'p50 ms':>9}{'p95 ms':>9}{'bounds ok':>11}{'iters':>8}{'steps':>8}")
        for m, r in res.items():
            print(
                f"{m:<13}{r['p50_ms']:>9.2f}{r['p95_ms']:>9.2f}{r['bounds_ok_rate']:>11.3f}"
                f"{r['_mean_iterations']:>8.1f}{r['_mean_duration_steps']:>8.2f}"
            )
        return 0
    r = run(chunks, n=args.chunks, seed=args.seed, params=params, progress=not args.json)
    if args.json:
        print(
            json.dumps(
                {
                    **{k: r[k] for k in ("p50_ms", "p95_ms", "bounds_ok_rate")},
                    "cpu_p50_ms": r["_cpu_p50_ms"],
                    "chunks": args.chunks,
                    "config": config,
                }
            )
        )
        return 0
    print(
        f"time_mode: {params.time_mode}, waypoints: {'hard' if ww is None else f'soft, w = {ww:g}'}, "
        f"keypoints: {keypoints} (from {config['stack']})"
    )
    print(f"{'metric':<22}{'value':>10}")
    print(f"{'refine p50 (ms)':<22}{r['p50_ms']:>10.2f}")
    print(f"{'refine p95 (ms)':<22}{r['p95_ms']:>10.2f}")
    print(f"{'refine max (ms)':<22}{r['_max_ms']:>10.2f}")
    print(f"{'refine CPU p50 (ms)':<22}{r['_cpu_p50_ms']:>10.2f}")
    print(f"{'refine CPU p95 (ms)':<22}{r['_cpu_p95_ms']:>10.2f}")
    print(f"{'bounds ok rate':<22}{r['bounds_ok_rate']:>10.3f}")
    print(f"{'mean iterations':<22}{r['_mean_iterations']:>10.1f}")
    print(f"{'mean duration (steps)':<22}{r['_mean_duration_steps']:>10.2f}")
    if r["_failures"]:
        print("out of bounds: " + ", ".join(f"{k} x{v}" for k, v in r["_failures"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
