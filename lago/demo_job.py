"""``lago demo``: the main job.

Runs a stack through ``lago up`` for a fixed time and then reports what every service said in
its telemetry. ``--stack`` picks the stack config; the default is the transport demo (a router, a
talker and a listener as separate processes) until the full LAGO stack config exists.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path
from typing import Sequence

from common.config import load_config
from common.messages import Telemetry
from common.service import setup_logging
from common.transport import Transport
from lago.launcher import Launcher, stack_commands

log = logging.getLogger("lago.demo")
ROOT = Path(__file__).resolve().parent.parent
TRANSPORT_DEMO = ROOT / "config" / "transport_demo.yaml"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lago demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--stack", default=str(TRANSPORT_DEMO), help=f"stack config (default {TRANSPORT_DEMO.relative_to(ROOT)})")
    p.add_argument("--duration", type=float, default=8.0, help="seconds to run (default 8)")
    args = p.parse_args(argv)
    setup_logging("demo")
    cfg = load_config(args.stack)
    launcher = Launcher(stack_commands(cfg, args.stack), router_listen=cfg.router.listen)
    tele: dict[str, Telemetry] = {}

    def run() -> None:
        launcher.run(args.duration)

    th = threading.Thread(target=run)
    th.start()
    probe = None
    try:
        time.sleep(0.5)
        probe = Transport(cfg, service="demo_probe")
        for name in cfg.services:
            # a dict assignment is atomic under the GIL: safe from Zenoh's callback thread
            probe.subscribe(Telemetry, lambda m: tele.__setitem__(m.service, m), topic=f"telemetry/{name}")
        th.join()
    except KeyboardInterrupt:
        launcher.stop()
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
