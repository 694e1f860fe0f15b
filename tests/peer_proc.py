"""A separate process for the transport tests: ``python tests/peer_proc.py MODE ENDPOINT``.

MODE ``echo``: answer every chunk/policy with a chunk/planned copy (source "planner").
MODE ``alive``: declare a liveliness token and wait to be killed.
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import ZenohConfig  # noqa: E402
from common.messages import PlannedChunk, PolicyChunk  # noqa: E402
from common.transport import Transport  # noqa: E402


def main() -> None:
    mode, endpoint = sys.argv[1], sys.argv[2]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    t = Transport(ZenohConfig(connect=[endpoint]), robot_id="t1", service="peer")
    try:
        if mode == "echo":
            pub = t.publisher(PlannedChunk)
            outbox: list[PolicyChunk] = []
            cv = threading.Condition()

            def on_chunk(msg: PolicyChunk) -> None:  # Zenoh thread: hand over, never publish here
                with cv:
                    outbox.append(msg)
                    cv.notify()

            t.subscribe(PolicyChunk, on_chunk)
            t.declare_alive("echo")
            while not stop.is_set():
                with cv:
                    cv.wait(0.05)
                    items, outbox[:] = list(outbox), []
                for m in items:
                    d = {
                        k: getattr(m, k)
                        for k in PolicyChunk.model_fields
                        if k not in ("schema_version", "robot_id", "seq", "stamp_ns")
                    }
                    pub.put(PlannedChunk(**d, source="planner", trigger="echo", plan_ms=0.0))
        else:
            t.declare_alive("victim")
            print("ready", flush=True)
            stop.wait()
    finally:
        t.close()


if __name__ == "__main__":
    main()
