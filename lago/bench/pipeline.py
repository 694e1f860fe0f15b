"""``lago bench pipeline``: the latency the pipeline adds between inference and the executor.

Runs the deployed stack (router, robot_sim, inference, planner, refiner as separate processes,
started as ``lago up`` starts them, from the stack file's service params) on a free loopback
port with the realtime clock, and measures, for every chunk, from the messages' own stamps:

    added = arrival of its ExecChunk - stamp_ns of its PolicyChunk

i.e. from the inference answer leaving (the PolicyChunk's sender stamp) to the refined chunk
reaching the executor: the hop to the planner, planning, the hop to the refiner, refinement and
the hop to robot_sim. The arrival is stamped by a probe session subscribed to ``chunk/exec``
next to robot_sim (a second subscriber of the same router, on the same host: the router sends
both the same sample). Stamps are ``time.monotonic_ns()`` of processes on one host, so they
compare. A breakdown uses the PlannedChunk's and the ExecChunk's own stamps.

Only the endpoints (a private loopback port), the clock (realtime), ``episodes`` (0: until
stopped) and robot_sim's logging, video and viewer (off) differ from the stack file; ``--param
SERVICE.KEY=VALUE`` changes any service parameter. Chunks are counted from the first refined
chunk on, for ``--seconds`` (default 45).

    lago bench pipeline --json    # added_p50_ms, added_p95_ms, n, breakdown, config
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

__all__ = ["bench_stack", "match_chunks", "run", "main"]


def bench_stack(cfg, port: int) -> dict:
    """The stack file of the benchmark: ``cfg``'s services and params on a private loopback port."""
    endpoint = f"tcp/127.0.0.1:{port}"
    data = cfg.model_dump(mode="json")
    data["zenoh"] = {**data["zenoh"], "mode": "client", "connect": [endpoint], "listen": []}
    data["router"] = {**data["router"], "listen": [endpoint]}
    data["launch_router"] = True
    sim = data["services"].setdefault("robot_sim", {"params": {}}).setdefault("params", {})
    sim.update({"clock": "realtime", "episodes": 0, "log_dir": None, "record": None, "viewer": False})
    for name in ("robot_sim", "inference", "planner", "refiner"):
        spec = data["services"].get(name)
        if spec is None or not spec.get("enabled", True):
            raise ValueError(f"the stack has no {name} service enabled: the pipeline bench needs all four")
    return data


def match_chunks(
    policy: list[tuple[int, object]],
    planned: list[tuple[int, object]],
    exec_: list[tuple[int, object]],
    since_ns: int = 0,
) -> list[dict]:
    """Per chunk answered once: the stamps of its three messages and the ExecChunk's arrival.

    Each list holds ``(arrival_ns, message)``. A chunk is keyed by (episode, request_id); one
    with more than one PolicyChunk (a re-sent request answered twice) is left out, since its
    ExecChunk cannot be told apart. Only chunks whose PolicyChunk left at or after ``since_ns``.
    """

    def by_key(items):
        out: dict[tuple[int, int], list] = {}
        for t, m in items:
            out.setdefault((m.episode, m.request_id), []).append((t, m))
        return out

    pol, pla, exe = by_key(policy), by_key(planned), by_key(exec_)
    rows = []
    for key, ps in pol.items():
        if len(ps) != 1 or key not in exe or key not in pla or len(pla[key]) != 1 or len(exe[key]) != 1:
            continue
        _, pc = ps[0]
        _, pl = pla[key][0]
        t_arr, ec = exe[key][0]
        if pc.stamp_ns < since_ns:
            continue
        rows.append(
            {
                "key": key,
                "added_ms": (t_arr - pc.stamp_ns) / 1e6,
                "to_planned_ms": (pl.stamp_ns - pc.stamp_ns) / 1e6,  # hop 1 + planning
                "to_exec_ms": (ec.stamp_ns - pl.stamp_ns) / 1e6,  # hop 2 + refinement
                "last_hop_ms": (t_arr - ec.stamp_ns) / 1e6,  # hop 3
                "plan_ms": float(ec.plan_ms),
                "refine_ms": float(ec.refine_ms),
                "inference_ms": float(ec.inference_ms),
                "source": ec.source,
            }
        )
    return rows


def _pcts(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"p50_ms": None, "p95_ms": None}
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95))}


def run(
    cfg, seconds: float = 45.0, startup_timeout_s: float = 240.0, progress: bool = True, workdir: Path | None = None
) -> dict:
    """Start the stack, measure for ``seconds`` after the first refined chunk, stop it; the JSON dict."""
    from common.config import load_config
    from common.messages import ExecChunk, PlannedChunk, PolicyChunk
    from lago.eval.run import free_port
    from lago.launcher import Launcher, open_probe, stack_commands

    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be > 0, got {seconds}")
    tmp = tempfile.TemporaryDirectory(prefix="lago-bench-pipeline-") if workdir is None else None
    wd = Path(tmp.name if tmp is not None else workdir)
    wd.mkdir(parents=True, exist_ok=True)
    data = bench_stack(cfg, free_port())
    cfg_path = wd / "stack.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    stack = load_config(cfg_path, env={})
    recs: dict[str, list] = {"policy": [], "planned": [], "exec": []}
    lock = threading.Lock()

    def rec(name):
        def f(m):
            t = time.monotonic_ns()
            with lock:
                recs[name].append((t, m))

        return f

    log_path = wd / "stack.log"
    try:
        with open(log_path, "w") as out:
            launcher = Launcher(stack_commands(stack, str(cfg_path)), router_listen=stack.router.listen, out=out)
            probe = None
            with launcher.background() as th:
                try:
                    time.sleep(0.3)
                    probe = open_probe(stack, "bench_pipeline", launcher, timeout_s=30.0)
                    if probe is None:
                        raise RuntimeError(f"no session on the stack's router; see {log_path}")
                    probe.subscribe(PolicyChunk, rec("policy"))
                    probe.subscribe(PlannedChunk, rec("planned"))
                    probe.subscribe(ExecChunk, rec("exec"))
                    t_start = time.monotonic()
                    if progress:
                        print(
                            "starting the stack (router, robot_sim, inference, planner, refiner)...",
                            file=sys.stderr,
                            flush=True,
                        )
                    while not recs["exec"]:
                        if not th.is_alive() or launcher.interrupted.is_set():
                            raise RuntimeError(f"the stack stopped; see {log_path}")
                        if time.monotonic() - t_start > startup_timeout_s:
                            raise RuntimeError(f"no refined chunk within {startup_timeout_s:.0f} s; see {log_path}")
                        time.sleep(0.1)
                    since = time.monotonic_ns()
                    bar = None
                    if progress:
                        from tqdm import tqdm

                        bar = tqdm(
                            total=int(math.ceil(seconds)), unit="s", desc="bench pipeline", file=sys.stderr, leave=False
                        )
                    t_end = time.monotonic() + seconds
                    while (left := t_end - time.monotonic()) > 0:
                        if not th.is_alive() or launcher.interrupted.is_set():
                            raise RuntimeError(f"the stack stopped during the run; see {log_path}")
                        time.sleep(min(1.0, left))
                        if bar is not None:
                            bar.n = min(bar.total, int(round(seconds - max(t_end - time.monotonic(), 0.0))))
                            with lock:
                                bar.set_postfix(chunks=sum(1 for t, _ in recs["exec"] if t >= since))
                            bar.refresh()
                    if bar is not None:
                        bar.close()
                    time.sleep(1.0)  # chunks in flight at the end arrive
                finally:
                    if probe is not None:
                        probe.close()
        if launcher.interrupted.is_set():
            raise KeyboardInterrupt
        with lock:
            rows = match_chunks(recs["policy"], recs["planned"], recs["exec"], since_ns=since)
        if not rows:
            raise RuntimeError(f"no chunk measured in {seconds:.0f} s; see {log_path}")
        added = [r["added_ms"] for r in rows]
        srcs: dict[str, int] = {}
        for r in rows:
            srcs[r["source"]] = srcs.get(r["source"], 0) + 1
        return {
            "added_p50_ms": float(np.percentile(added, 50)),
            "added_p95_ms": float(np.percentile(added, 95)),
            "added_max_ms": float(np.max(added)),
            "n": len(rows),
            "seconds": seconds,
            "breakdown": {
                "to_planned": _pcts([r["to_planned_ms"] for r in rows]),
                "to_exec": _pcts([r["to_exec_ms"] for r in rows]),
                "last_hop": _pcts([r["last_hop_ms"] for r in rows]),
                "plan": _pcts([r["plan_ms"] for r in rows]),
                "refine": _pcts([r["refine_ms"] for r in rows]),
                "inference": _pcts([r["inference_ms"] for r in rows]),
            },
            "sources": srcs,
            "config": {
                "services": {k: v.get("params", {}) for k, v in data["services"].items()},
                "timing": data["timing"],
                "limits": data["limits"],
            },
        }
    finally:
        if tmp is not None:
            tmp.cleanup()


def main(argv: Sequence[str] | None = None) -> int:
    from lago.bench.deployed import add_config_args, config_source, stack_from_args

    p = argparse.ArgumentParser(
        prog="lago bench pipeline",
        description="Added latency from the inference answer leaving (PolicyChunk stamp) to the refined chunk "
        "reaching the executor (planner + refiner + three hops), p50/p95, in the deployed stack run "
        "on loopback with the realtime clock.",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=45.0,
        help="measure for this long after the first refined chunk (default 45; startup not included)",
    )
    p.add_argument(
        "--startup-timeout",
        type=float,
        default=240.0,
        help="give up when no refined chunk arrives within this many seconds of the start (default 240)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout (progress stays on stderr)")
    add_config_args(p, "robot_sim, inference, planner, refiner")
    args = p.parse_args(argv)
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        p.error("--seconds must be > 0")
    try:
        cfg = stack_from_args(args)
        res = run(cfg, args.seconds, args.startup_timeout, progress=True)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"lago bench pipeline: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lago bench pipeline: interrupted; the stack was stopped", file=sys.stderr)
        return 130
    res["config"]["stack"] = config_source(args)
    if args.json:
        print(json.dumps(res))
        return 0
    b = res["breakdown"]
    print(f"{res['n']} chunks in {res['seconds']:.0f} s (stack {res['config']['stack']}, realtime clock)")
    print(f"{'':<34}{'p50 ms':>9}{'p95 ms':>9}")
    print(f"{'added (policy stamp -> executor)':<34}{res['added_p50_ms']:>9.2f}{res['added_p95_ms']:>9.2f}")
    for name, label in (
        ("to_planned", "  hop 1 + planning"),
        ("to_exec", "  hop 2 + refinement"),
        ("last_hop", "  hop 3"),
        ("plan", "  plan_ms (planner's own)"),
        ("refine", "  refine_ms (refiner's own)"),
        ("inference", "inference_ms (not in added)"),
    ):
        print(f"{label:<34}{b[name]['p50_ms']:>9.2f}{b[name]['p95_ms']:>9.2f}")
    print("chunk sources: " + ", ".join(f"{k}={v}" for k, v in sorted(res["sources"].items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
