"""``lago status``: which services are alive (liveliness tokens) and their latest telemetry.

The router has no liveliness token: it is listed as alive when this command's client session
reached it (Zenoh reports the router's id), so against ``lago up`` the table has five rows, the
router and the four services. ``--service NAME`` (``router`` included) is the healthcheck that
docker-compose.yml runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Sequence

import zenoh

from common.codec import DecodeError, decode
from common.config import load_config
from common.keys import alive_pattern, service_of_alive_key, telemetry_pattern
from common.messages import Telemetry
from common.transport import open_session


ROUTER = "router"


def snapshot(config_path: str | None = None, wait_s: float = 1.2) -> dict[str, dict]:
    """``{service: {"alive": bool, "telemetry": dict | None}}`` for the configured robot.

    ``wait_s``: how long to collect telemetry (published at 1 Hz); 0 checks liveliness only. The
    ``router`` entry is alive when the session is connected to a router (it also has ``zid``).
    Raises ``zenoh.ZError`` when no router answers within 5 s.
    """
    cfg = load_config(config_path)
    out: dict[str, dict] = {}
    lock = threading.Lock()

    def on_tele(sample: zenoh.Sample) -> None:
        try:
            t = decode(sample.payload.to_bytes(), Telemetry)
        except DecodeError:
            return
        with lock:
            out.setdefault(t.service, {"alive": False, "telemetry": None})["telemetry"] = t.model_dump(mode="json")

    # a healthcheck must answer, not wait forever for a router that is down
    session = open_session(cfg.zenoh.model_copy(update={"extra": {"connect/timeout_ms": 5000, **cfg.zenoh.extra}}))
    try:
        routers = [str(z) for z in session.info.routers_zid()]
        if cfg.zenoh.mode == "client":
            out[ROUTER] = {"alive": bool(routers), "telemetry": None, "zid": routers[0] if routers else None}
        sub = session.declare_subscriber(telemetry_pattern(cfg.robot_id), on_tele)
        for reply in session.liveliness().get(alive_pattern(cfg.robot_id), timeout=max(wait_s, 1.0)):
            if reply.ok is not None:
                _, svc = service_of_alive_key(str(reply.ok.key_expr))
                with lock:
                    out.setdefault(svc, {"alive": False, "telemetry": None})["alive"] = True
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    finally:
        session.close()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago status",
        description="List live services (liveliness tokens; the router "
        "when this client reaches it) and their telemetry. With --service, exit 0 if that service "
        "is alive and 1 otherwise (the docker-compose healthcheck). Exits 1 when no router answers "
        "within 5 s.",
    )
    p.add_argument("--config", help="stack config (default: $LAGO_CONFIG or config/stack.yaml)")
    p.add_argument("--service", help="check one service only (e.g. planner, or router)")
    p.add_argument(
        "--wait",
        type=float,
        default=1.2,
        help="seconds to collect telemetry (default 1.2; --service checks liveliness only)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if not (args.wait >= 0):
        p.error("--wait must be >= 0")
    try:
        snap = snapshot(args.config, 0.0 if args.service else args.wait)
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago status: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"{args.service or 'router'}: router unreachable ({exc})")
        return 1
    if args.service:
        alive = snap.get(args.service, {}).get("alive", False)
        if args.json:
            print(json.dumps({"service": args.service, "alive": alive}))
        else:
            print(f"{args.service}: {'alive' if alive else 'NOT alive'}")
        return 0 if alive else 1
    if args.json:
        print(json.dumps(snap))
        return 0
    if not any(s["alive"] for name, s in snap.items() if name != ROUTER):
        print("no live services" + ("" if snap.get(ROUTER, {}).get("alive") else " (and no router)"))
        return 1
    print(f"{'service':<14} {'alive':<6} {'uptime':>8}  counters / latency p50")
    for name in sorted(snap):
        s = snap[name]
        t = s["telemetry"] or {}
        ctr = ", ".join(f"{k}={v}" for k, v in sorted((t.get("counters") or {}).items()))
        lat = ", ".join(f"{k} {v['p50_ms']:.1f}ms" for k, v in sorted((t.get("latency") or {}).items()))
        up = f"{t['uptime_s']:.0f}s" if t else "-"
        if name == ROUTER and s.get("zid"):
            ctr = f"zid {s['zid']}"
        print(f"{name:<14} {'yes' if s['alive'] else 'no':<6} {up:>8}  {ctr}{' | ' + lat if lat else ''}")
        wd = watchdog_line(t)
        if wd:
            print(f"{'':<14} {'':<6} {'':>8}  {wd}")
    return 0


def watchdog_line(tele: dict) -> str:
    """The executor's driver watchdog from robot_sim's telemetry: per driver call p50/p99, the
    over-budget count, and a latched fault; "" for a service without one."""
    lat = {k[len("driver_") :]: v for k, v in (tele.get("latency") or {}).items() if k.startswith("driver_")}
    if not lat:
        return ""
    calls = ", ".join(f"{c} {v['p50_ms']:.2f}/{v['p99_ms']:.2f}ms" for c, v in sorted(lat.items()))
    over = (tele.get("counters") or {}).get("driver_over_budget", 0)
    latched = (tele.get("gauges") or {}).get("fault_latched", 0.0) > 0
    return f"driver watchdog (p50/p99): {calls}; over budget {over}" + (
        "; FAULT LATCHED (lago clear-fault)" if latched else ""
    )
