"""Shared fixtures: a real Zenoh router on a free loopback port, polling helpers."""

from __future__ import annotations

import os

# numpy's BLAS in this process: the planner's and refiner's small solves only pay thread
# overhead on two shared cores (set before numpy loads; the stacks' processes set their own)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest
from hypothesis import settings

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("MUJOCO_GL", "egl")

# property tests draw the same examples on every run (a failure reproduces, CI does not flake);
# LAGO_HYPOTHESIS=explore draws new ones, to search for cases the fixed draw misses
settings.register_profile("fixed", derandomize=True, database=None)
settings.register_profile("explore")
settings.load_profile("fixed" if os.environ.get("LAGO_HYPOTHESIS") != "explore" else "explore")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval)
    return pred()


def lago_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "lago.cli", *args]


@pytest.fixture
def router():
    """A ``lago router`` process; yields its endpoint."""
    from lago.launcher import wait_for_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        lago_cmd("router", "--listen", endpoint), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    assert wait_for_port(endpoint, 15.0), "router did not start"
    yield endpoint
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture
def stack_file(tmp_path):
    """Write a stack config with a given router endpoint and services; returns its path."""

    def make(endpoint: str, services: dict | None = None, **extra) -> Path:
        import yaml

        cfg = {
            "robot_id": "t1",
            "zenoh": {"mode": "client", "connect": [endpoint]},
            "router": {"listen": [endpoint]},
            "services": services or {},
            **extra,
        }
        p = tmp_path / "stack.yaml"
        p.write_text(yaml.safe_dump(cfg))
        return p

    return make


def pytest_collection_modifyitems(config, items):
    """Tests marked ``slow`` (long soaks, 100-seed sweeps) run only with LAGO_SLOW=1."""
    if os.environ.get("LAGO_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow; set LAGO_SLOW=1 to run")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


class ServiceProc:
    """A ``lago serve NAME`` process plus a probe transport on the same router."""

    def __init__(self, name: str, cfg_path: Path, endpoint: str):
        from common.config import ZenohConfig
        from common.messages import Telemetry
        from common.transport import Transport

        self.name = name
        self.proc = subprocess.Popen(
            lago_cmd("serve", name, "--config", str(cfg_path)),
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
        )
        self.probe = Transport(ZenohConfig(connect=[endpoint]), robot_id="t1", service="probe")
        self.telemetry: list = []
        self.probe.subscribe(Telemetry, self.telemetry.append, topic=f"telemetry/{name}")

    def wait_up(self, timeout: float = 60) -> None:
        assert wait_until(lambda: bool(self.telemetry) or self.proc.poll() is not None, timeout), (
            f"{self.name} did not start"
        )
        assert self.proc.poll() is None, f"{self.name} exited: {self.proc.stderr.read()[-2000:]}"

    def counter(self, key: str) -> int:
        return self.telemetry[-1].counters.get(key, 0) if self.telemetry else 0

    def close(self) -> None:
        self.probe.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture
def serve(router, stack_file):
    """Start ``lago serve NAME`` with the given services config; closes everything afterwards."""
    procs: list[ServiceProc] = []

    def start(name: str, services: dict | None = None) -> ServiceProc:
        sp = ServiceProc(name, stack_file(router, services or {}), router)
        procs.append(sp)
        sp.wait_up()
        return sp

    yield start
    for sp in procs:
        sp.close()


def bounded(fn, *args, seconds: float = 2.0, peak_mb: float = 200.0, **kw):
    """Run ``fn``; return its result or the exception it raised, asserting its CPU time (this
    thread's, so other processes' load does not count) and its peak Python memory."""
    import tracemalloc

    tracemalloc.start()
    t0 = time.thread_time()
    try:
        out = fn(*args, **kw)
    except Exception as exc:  # the caller checks which
        out = exc
    finally:
        dt = time.thread_time() - t0
        peak = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
    assert dt < seconds, f"{fn.__name__} took {dt:.2f} s"
    assert peak < peak_mb, f"{fn.__name__} peaked at {peak:.0f} MB"
    return out
