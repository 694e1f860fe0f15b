"""``lago up``: starts the stack as processes, restarts a killed member, stops cleanly."""

from __future__ import annotations

import os
import signal
import subprocess

from common.config import ZenohConfig, load_config
from common.messages import Telemetry
from common.transport import Transport
from lago.launcher import stack_commands
from tests.conftest import ROOT, free_port, lago_cmd, wait_until


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_stack_commands_follow_config(stack_file):
    p = stack_file(
        "tcp/127.0.0.1:1", {"demo_talker": {"args": ["--log-level", "DEBUG"]}, "demo_listener": {"enabled": False}}
    )
    specs = stack_commands(load_config(p, env={}), str(p))
    assert [s.name for s in specs] == ["router", "demo_talker"]
    assert specs[1].argv == ["serve", "demo_talker", "--config", str(p), "--log-level", "DEBUG"]


def test_up_restarts_a_killed_service_and_stops_cleanly(stack_file):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = stack_file(endpoint, {"demo_talker": {"params": {"rate_hz": 20}}, "demo_listener": {}})
    up = subprocess.Popen(
        lago_cmd("up", "--config", str(cfg)),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    pids: dict[str, int] = {}
    try:
        from lago.launcher import wait_for_port

        assert wait_for_port(endpoint, 20)
        t = Transport(ZenohConfig(connect=[endpoint]), robot_id="t1", service="probe")
        try:
            t.subscribe(Telemetry, lambda m: pids.__setitem__(m.service, m.pid), topic="telemetry/demo_talker")
            t.subscribe(Telemetry, lambda m: pids.__setitem__(m.service, m.pid), topic="telemetry/demo_listener")
            assert wait_until(lambda: {"demo_talker", "demo_listener"} <= pids.keys(), 30), pids
            first = pids["demo_talker"]
            os.kill(first, signal.SIGKILL)
            assert wait_until(lambda: pids["demo_talker"] != first, 30), "talker was not restarted"
            assert not _pid_alive(first)
            all_pids = dict(pids)
        finally:
            t.close()
        up.send_signal(signal.SIGINT)
        out, _ = up.communicate(timeout=30)
        assert up.returncode == 0, out
        assert "restarted demo_talker" in out
        assert "stack stopped" in out
        assert wait_until(lambda: not any(_pid_alive(p) for p in all_pids.values()), 5)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait()
