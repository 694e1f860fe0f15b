"""Benchmark of the executor's realtime control loop and step clock.

Runs the executor at the control rate in ``realtime`` mode against a cheap kinematic robot (a
first-order lag: the bench measures the loop and the clock, not physics) while a busy
subprocess loads another core, and feeds it a new plain chunk every 0.8 s. Reports the achieved
rate and the error of every control period against its nominal length.

The executor is configured as robot_sim configures it: ``ExecutorConfig.from_stack`` on the
stack file's timing and limits, with robot_sim's ``rt_priority`` (``--config``, ``--param
robot_sim.rt_priority=0`` or ``--rt-priority`` select others); the JSON output lists them under
``config``.

    lago bench executor --seconds 60 --json
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import threading
import time

import numpy as np

from common.config import DEFAULT_TIMING
from common.execution import Executor, ExecutorConfig
from common.robot import Observation, Robot, RobotState

__all__ = ["LagRobot", "main", "run_bench"]

_ROT0 = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


class LagRobot(Robot):
    """Kinematic end effector following its target with a first-order lag (time constant tau_s)."""

    def __init__(
        self, control_hz: float = DEFAULT_TIMING.control_hz, tau_s: float = 0.03, start=(0.5, 0.0, 0.3)
    ) -> None:
        self.control_hz = float(control_hz)
        self._alpha = 1.0 - math.exp(-1.0 / (self.control_hz * tau_s))
        self._h = 1.0 / self.control_hz
        self.p = np.array(start, dtype=np.float64)
        self.v = np.zeros(3)
        self.r = _ROT0.copy()
        self.g = 1.0
        self._target = np.concatenate([self.p, self.r, [self.g]])

    def read_state(self) -> RobotState:
        return RobotState(self.p.copy(), self.r.copy(), self.v.copy(), self.g)

    def observe(self) -> Observation:
        return Observation(np.concatenate([self.p, self.r, [self.g]]).astype(np.float32))

    def command(self, action: np.ndarray) -> None:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (10,) or not np.all(np.isfinite(a)):
            raise ValueError("action: must be 10 finite numbers")
        self._target = a

    def advance(self) -> None:
        new = self.p + self._alpha * (self._target[0:3] - self.p)
        self.v = (new - self.p) / self._h
        self.p = new
        self.r = self._target[3:9].copy()
        self.g = float(self._target[9])


def _busy(stop_after_s: float) -> None:
    """Load one core until terminated (or a safety time-out)."""
    t_end = time.monotonic() + stop_after_s
    x = 0.0
    while time.monotonic() < t_end:
        for i in range(10_000):
            x += math.sin(i) * 1e-9


def _circle_chunk(t: int, T_p: int, dt: float) -> np.ndarray:
    """A plain chunk on a slow horizontal circle (0.08 m radius, 4 s period)."""
    k = t + np.arange(T_p)
    w = 2.0 * math.pi / 4.0 * dt
    a = np.zeros((T_p, 10))
    a[:, 0] = 0.5 + 0.08 * np.cos(w * k)
    a[:, 1] = 0.08 * np.sin(w * k)
    a[:, 2] = 0.3
    a[:, 3:9] = _ROT0
    a[:, 9] = 0.5 + 0.5 * np.sin(w * k)
    return a


def deployed_config(stack=None, **overrides) -> ExecutorConfig:
    """The realtime executor robot_sim runs for the stack config ``stack`` (default: the one the
    service loads): ``ExecutorConfig.from_stack`` with robot_sim's ``rt_priority``."""
    from common.config import load_config
    from lago.bench.deployed import service_params
    from services.robot_sim.server import RobotSimParams

    stack = stack if stack is not None else load_config()
    p = service_params(stack, "robot_sim", RobotSimParams)
    return ExecutorConfig.from_stack(
        stack.timing, stack.limits, stack.watchdog, **{"mode": "realtime", "rt_priority": p.rt_priority, **overrides}
    )


def run_bench(
    seconds: float = 60.0,
    spin_ms: float | None = None,
    load: bool = True,
    feed_s: float = 0.8,
    rt_priority: int | None = None,
    progress: bool = True,
    cfg: ExecutorConfig | None = None,
) -> dict:
    """``cfg``: the executor's config (default :func:`deployed_config`); ``spin_ms`` and
    ``rt_priority`` override it where given."""
    over = {
        k: v
        for k, v in (("spin_s", None if spin_ms is None else spin_ms * 1e-3), ("rt_priority", rt_priority))
        if v is not None
    }
    import dataclasses

    cfg = dataclasses.replace(cfg, **over) if cfg is not None else deployed_config(**over)
    rt_priority = cfg.rt_priority
    robot = LagRobot(cfg.control_hz)
    ex = Executor(robot, cfg)
    n_total = int(round(seconds * cfg.control_hz))
    stop = threading.Event()

    def feeder() -> None:
        latest = None
        while not stop.wait(feed_s):
            reqs = ex.pop_requests()
            if reqs:
                latest = reqs[-1]
            if latest is not None:
                ex.submit_chunk(
                    latest.request_id,
                    latest.obs_step,
                    _circle_chunk(latest.obs_step, cfg.T_p, cfg.dt),
                    None,
                    np.array([0.5, 0.0, 0.3]),
                    {"source": "bench"},
                )
                latest = None

    proc = None
    if load:
        proc = multiprocessing.get_context("spawn").Process(target=_busy, args=(seconds + 30.0,), daemon=True)
        proc.start()
    th = threading.Thread(target=feeder, daemon=True)
    try:
        from tqdm import tqdm

        bar = tqdm(total=n_total, unit="tick", file=sys.stderr, disable=not progress, leave=False)
        ex.start_episode(0)
        th.start()
        t0 = time.perf_counter()
        done = 0
        while done < n_total:
            k = min(int(cfg.control_hz), n_total - done)
            ex.run(n_ticks=k)
            done += k
            bar.update(k)
        wall = time.perf_counter() - t0
        bar.close()
        fifo = ex.sched_fifo
        if rt_priority > 0 and not fifo:
            print("note: SCHED_FIFO not permitted; ran under the ordinary scheduler", file=sys.stderr)
    finally:
        stop.set()
        if proc is not None:
            proc.terminate()
            proc.join(timeout=5.0)
        if th.is_alive():
            th.join(timeout=5.0)
    log = ex.executed_log()
    t = log["t"]
    period = np.diff(t)
    err_ms = np.abs(period - 1.0 / cfg.control_hz) * 1e3
    c = ex.counters
    return {
        "rate_hz": float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 else 0.0,
        "p50_period_err_ms": float(np.percentile(err_ms, 50)) if err_ms.size else float("nan"),
        "p99_period_err_ms": float(np.percentile(err_ms, 99)) if err_ms.size else float("nan"),
        "realtime_factor": float(len(t) / cfg.control_hz / wall) if wall > 0 else float("nan"),
        "_extra": {
            "max_period_err_ms": float(err_ms.max()) if err_ms.size else float("nan"),
            "chunks_accepted": c["chunks_accepted"],
            "late_ticks": c["late_ticks"],
            "skipped_ticks": c["skipped_ticks"],
            "starvation_events": c["starvation_events"],
            "t_d": ex.t_d,
            "sched_fifo": fifo,
        },
        "_config": cfg,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="lago bench executor",
        description="Time the executor's realtime control loop (100 Hz) under CPU load on another core.",
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="how long to run the loop (default 60)")
    ap.add_argument(
        "--spin-ms",
        type=float,
        default=None,
        help="spin this long before each deadline instead of sleeping (0 = plain sleep; default: the executor's, 1)",
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="SCHED_FIFO priority of the control thread (1..99; 0 = ordinary scheduler; "
        "default: the stack's robot_sim rt_priority)",
    )
    ap.add_argument("--no-load", action="store_true", help="do not start the busy subprocess")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    from lago.bench.deployed import add_config_args, config_source, describe, stack_from_args

    add_config_args(ap, "robot_sim")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        ap.error("--seconds must be > 0")
    if args.spin_ms is not None and not (math.isfinite(args.spin_ms) and args.spin_ms >= 0):
        ap.error("--spin-ms must be >= 0")
    if args.rt_priority is not None and not 0 <= args.rt_priority <= 99:
        ap.error("--rt-priority must be in [0, 99]")
    try:
        cfg = deployed_config(stack_from_args(args))
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago bench executor: {exc}", file=sys.stderr)
        return 2
    res = run_bench(
        args.seconds, args.spin_ms, load=not args.no_load, rt_priority=args.rt_priority, progress=not args.json, cfg=cfg
    )
    extra = res.pop("_extra")
    config = {"stack": config_source(args), "executor": describe(res.pop("_config"))}
    if args.json:
        print(json.dumps({**res, "config": config}))
    else:
        for k, v in {**res, **extra}.items():
            print(f"{k:>20}: {v:.3f}" if isinstance(v, float) else f"{k:>20}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
