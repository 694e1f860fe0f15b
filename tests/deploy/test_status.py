"""``lago status`` against a live stack: the table, and ``--service NAME`` as the compose healthcheck.

The stack is ``lago up --config config/compose.yaml`` (the containers' stack file) on a free
loopback port, with the refiner disabled so one healthcheck must fail while the others pass.
Every healthcheck command is read from docker-compose.yml and run as written (``lago`` is this
interpreter's ``-m lago.cli``), with the ``LAGO_*`` overrides compose itself would pass.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid

import pytest
import yaml

from tests.conftest import ROOT, free_port, wait_until

COMPOSE_CONFIG = "config/compose.yaml"
RUNNING = ("robot_sim", "inference", "planner")
DISABLED = "refiner"


def _healthcheck(name: str) -> list[str]:
    test = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"][name]["healthcheck"]["test"]
    assert test[0] == "CMD" and test[1] == "lago", test
    return [sys.executable, "-m", "lago.cli", *test[2:]]


def _run(cmd: list[str], env: dict, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def stack(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAGO_")}
    env.update(
        {
            "OPENBLAS_NUM_THREADS": "1",
            "LAGO_ROBOT_ID": f"st{uuid.uuid4().hex[:8]}",
            "LAGO_ROUTER__LISTEN": endpoint,
            "LAGO_ZENOH__CONNECT": endpoint,
            "LAGO_SERVICES__ROBOT_SIM__PARAMS__LOG_DIR": str(tmp_path / "episodes"),
            "LAGO_SERVICES__INFERENCE__PARAMS__DEVICE": "cpu",
            "LAGO_SERVICES__INFERENCE__PARAMS__THREADS": "1",
            f"LAGO_SERVICES__{DISABLED.upper()}__ENABLED": "false",
        }
    )
    log = open(tmp_path / "up.log", "w")
    up = subprocess.Popen(
        [sys.executable, "-m", "lago.cli", "up", "--config", COMPOSE_CONFIG],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        yield up, env, tmp_path / "up.log"
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)  # lago up stops its services, then the router
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
        log.close()


def _alive(env: dict) -> dict[str, bool]:
    r = _run([sys.executable, "-m", "lago.cli", "status", "--config", COMPOSE_CONFIG, "--json", "--wait", "0"], env)
    if r.returncode != 0 or not r.stdout.strip():
        return {}
    return {k: v["alive"] for k, v in json.loads(r.stdout).items()}


def test_status_table_and_healthchecks_on_a_live_stack(stack):
    up, env, log = stack
    assert wait_until(lambda: all(_alive(env).get(s) for s in RUNNING) or up.poll() is not None, 120, interval=0.5), (
        f"services did not come up:\n{log.read_text()[-3000:]}"
    )
    assert up.poll() is None, log.read_text()[-3000:]

    # the table: one row per live process, the router included; the disabled refiner is absent
    r = _run([sys.executable, "-m", "lago.cli", "status", "--config", COMPOSE_CONFIG, "--wait", "1.5"], env)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {line.split()[0]: line.split()[1] for line in r.stdout.splitlines()[1:] if line.strip()}
    assert rows == {"router": "yes", **{s: "yes" for s in RUNNING}}, r.stdout
    # telemetry (1 Hz) made it into the table: every service reports its uptime
    for line in r.stdout.splitlines()[1:]:
        if not line.startswith("router"):
            assert line.split()[2].endswith("s"), line

    # the compose healthchecks, exactly as docker-compose.yml writes them
    for name in ("router", *RUNNING):
        r = _run(_healthcheck(name), env)
        assert r.returncode == 0, (name, r.stdout, r.stderr)
        assert r.stdout.strip() == f"{name}: alive", r.stdout
    r = _run(_healthcheck(DISABLED), env)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert r.stdout.strip() == f"{DISABLED}: NOT alive"

    # the whole stack stopped: no router to reach, every healthcheck fails, and fails in time
    up.send_signal(signal.SIGTERM)
    up.wait(30)
    for name in ("router", "planner"):
        t0 = time.monotonic()
        r = _run(_healthcheck(name), env)
        assert r.returncode == 1, (name, r.stdout, r.stderr)
        assert "router unreachable" in r.stdout
        assert time.monotonic() - t0 < 10.0  # compose's healthcheck timeout
