"""Shared fixtures: a real Zenoh router on a free loopback port, polling helpers."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("MUJOCO_GL", "egl")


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
    proc = subprocess.Popen(lago_cmd("router", "--listen", endpoint), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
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

        cfg = {"robot_id": "t1", "zenoh": {"mode": "client", "connect": [endpoint]},
               "router": {"listen": [endpoint]}, "services": services or {}, **extra}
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
