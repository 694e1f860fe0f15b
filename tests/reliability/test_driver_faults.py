"""Driver faults on a hardware-like driver, through the launcher (realtime, full stack).

One stack, four episodes, one injected fault each (``faulty_arm.FaultyServoArm``): an exception
in ``read_state``, NaN from ``read_state``, an exception in ``command``, a 30 ms ``command()``.
Each must end with the episode's ``end`` event (``aborted``, a reason naming the driver call), a
robot commanded to rest, a latched fault (``FaultStatus``, the fault file) and no new episode,
hence no reset, until ``lago clear-fault`` is run. Then a new robot_sim process on the same fault
file starts latched: nothing resets the robot unattended, restarts included.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from common.execution import FLAG_FAULT, ExecutorConfig
from common.messages import FaultStatus
from tests.conftest import ROOT, wait_until
from tests.reliability.stack import Stack
from tests.test_execution import check_limits

FAULTS = [  # (injected fault, what the published reason must contain, the executor brakes)
    # the servo arm's observe() reads the state too: whichever of the two the loop calls first
    # after the fault names itself ("read_state() raised ..." or "observe() raised ...")
    ("read_state_raise", "() raised RuntimeError: encoder bus timeout", True),
    ("read_state_nan", "read_state() returned a non-finite state", True),
    ("command_raise", "command() raised RuntimeError: controller refused the command", False),
    ("command_slow", "watchdog: command() took", True),
]


def _clear(cfg_path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "lago.cli",
            "clear-fault",
            "--config",
            str(cfg_path),
            "--operator",
            "test",
            "--timeout",
            "20",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def _params(tmp_path, faults, episodes_fault_file):
    return {
        "robot_sim": {
            "driver": "tests.reliability.faulty_arm:FaultyServoArm",
            "fault_file": str(episodes_fault_file),
            "driver_params": {"faults": faults, "fault_after_s": 1.5, "time_limit_s": 20.0},
        }
    }


@pytest.mark.timeout(400)
def test_each_fault_stops_latches_and_waits_for_the_operator(tmp_path):
    fault_file = tmp_path / "fault.json"
    statuses: list[tuple[float, FaultStatus]] = []
    lock = threading.Lock()
    cfg = ExecutorConfig()
    with Stack(
        tmp_path,
        clock="realtime",
        episodes=len(FAULTS),
        seed=1000,
        name="faults",
        extra_params=_params(tmp_path, [f for f, _, _ in FAULTS], fault_file),
    ) as s:

        def on_status(m):
            with lock:
                statuses.append((time.monotonic(), m))

        s.probe.subscribe(FaultStatus, on_status)

        def events(kind, ep):
            return [m for _, m in s.rec.episodes if m.event == kind and m.episode == ep]

        for ep, (fault, reason, brakes) in enumerate(FAULTS):
            assert wait_until(lambda: bool(events("end", ep)), 150 if ep == 0 else 60, 0.05), (
                f"episode {ep} ({fault}) did not end:\n" + s.log_text()[-4000:]
            )
            end = events("end", ep)[0]
            assert end.outcome == "aborted" and end.reason is not None and reason in end.reason, (fault, end)
            # latched: published, persisted, and no next episode (so no reset) while nobody clears it
            assert wait_until(lambda: any(m.latched and reason in m.reason for _, m in list(statuses)), 10, 0.05), fault
            rec = json.loads(fault_file.read_text())
            assert rec["state"] == "fault" and reason in rec["reason"]
            time.sleep(2.5)
            assert not events("start", ep + 1), f"{fault}: an episode started unattended"
            assert s.alive("robot_sim") or ep == len(FAULTS) - 1  # after the last episode it exits, latched
            # the robot was stopped: the episode log ends at rest, within the limits in wall time
            log = s.episode_log(ep)
            cmd, t, flags = log.cmd, log.t, log.flags
            check_limits(cmd, cmd[0, 0:3], cfg, times=t, t_start=t[0] - 0.01, acc=False)  # real clock
            stop = (flags & FLAG_FAULT) != 0
            assert stop.any() == brakes, fault
            if brakes:
                assert np.all(stop[np.argmax(stop) :])
                assert np.allclose(cmd[-1], cmd[-2]), "not at rest"
            k = int(np.argmax(stop)) if stop.any() else len(t)
            seg = slice(max(k - 2, 0), k)
            v_fault = float((np.abs(np.diff(cmd[seg, 0:3], axis=0)) / np.diff(t[seg])[:, None]).max(initial=0.0))
            stop_s = float(t[-1] - t[k - 1]) if stop.any() else 0.0
            print(
                f"FAULT {fault}: outcome {end.outcome}; reason: {end.reason}; speed at the fault {v_fault:.3f} m/s "
                f"per axis; {int(stop.sum())} stop commands over {stop_s:.3f} s; latched, no episode start in 2.5 s"
            )
            if ep + 1 < len(FAULTS):
                t_clear = time.monotonic()
                r = _clear(s.cfg_path)
                assert r.returncode == 0 and "fault cleared" in r.stdout, r.stdout + r.stderr
                assert wait_until(lambda: bool(events("start", ep + 1)), 20, 0.05), "no episode after the clear"
                print(f"FAULT {fault}: lago clear-fault -> next episode start after {time.monotonic() - t_clear:.1f} s")
                assert not fault_file.exists() or json.loads(fault_file.read_text())["state"] == "running"
        # the last fault stays latched; robot_sim has no episode left and exits (exit code 0)
        assert wait_until(lambda: not s.alive("robot_sim"), 30, 0.1)
        assert s.launcher.child("robot_sim").restarts == 0
        log_text = s.log_text()
    assert log_text.count("driver fault, stopping") >= len(FAULTS)
    assert "fault cleared by test" in log_text
    assert json.loads(fault_file.read_text())["state"] == "fault"

    # a new process (a restart, or the next `lago up`) finds the latch and does not reset the robot
    with Stack(
        tmp_path,
        clock="realtime",
        episodes=1,
        seed=1000,
        name="restart",
        extra_params=_params(tmp_path, [], fault_file),
    ) as s2:
        seen: list[FaultStatus] = []
        s2.probe.subscribe(FaultStatus, seen.append)
        assert wait_until(lambda: any(m.latched for m in seen), 150, 0.1), s2.log_text()[-3000:]
        assert "watchdog: command() took" in [m for m in seen if m.latched][0].reason
        time.sleep(2.0)
        assert not [m for _, m in s2.rec.episodes if m.event == "start"], "reset without an operator"
        r = _clear(s2.cfg_path)
        assert r.returncode == 0 and "fault cleared" in r.stdout, r.stdout + r.stderr
        assert wait_until(lambda: any(m.event == "start" for _, m in s2.rec.episodes), 20, 0.05)
