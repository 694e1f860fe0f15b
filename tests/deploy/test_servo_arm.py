"""The servo arm: the ideal arm run like hardware (its own servo thread, ``is_simulated`` False),
alone, under the realtime executor in process, and through the full multi-process stack."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.execution import Executor, ExecutorConfig
from common.messages import EpisodeEvent
from services.robot_sim.ideal_arm import ServoArm
from services.robot_sim.server import RobotSimParams, make_robot
from tests.conftest import wait_until
from tests.test_execution import check_limits, line_chunk


def test_it_moves_by_itself_in_wall_time_after_its_latency(tmp_path):
    rec = tmp_path / "cmds.npz"
    arm = make_robot(
        RobotSimParams(
            driver="servo", task="pick_place", driver_params={"command_latency_s": 0.05, "record_commands": str(rec)}
        )
    )
    try:
        assert isinstance(arm, ServoArm) and not arm.is_simulated
        p0 = arm.read_state().ee_pos
        target = arm.read_state().as_action()
        target[0] += 0.05
        t0 = time.perf_counter()
        arm.command(target)
        assert time.perf_counter() - t0 < 0.005  # command() returns at once
        arm.advance()  # and so does advance(): the servo moves the arm
        time.sleep(0.02)
        assert np.allclose(arm.read_state().ee_pos, p0)  # not before the 50 ms latency
        assert wait_until(lambda: abs(arm.read_state().ee_pos[0] - target[0]) < 1e-3, 3.0, 0.01)
        assert arm.time > 0.05  # episode time is wall time
        with pytest.raises(ValueError, match="non-finite"):
            arm.command(np.full(10, np.nan))
    finally:
        arm.close()
        arm.close()  # close() may be called more than once
    with np.load(rec) as z:
        assert z["cmd"].shape == (1, 10) and z["t"].shape == (1,)


def test_realtime_executor_drives_it_within_wall_clock_limits():
    arm = ServoArm("pick_place", time_limit_s=5.0)
    try:
        ex = Executor(arm, ExecutorConfig(mode="realtime"))
        ex.start_episode(0)
        start = ex.state().cmd_pos.copy()
        q = ex.tick().request
        ex.submit_chunk(q.request_id, q.obs_step, line_chunk(0, start, [0.03, 0.0, 0.0]), None, np.zeros(3), {})
        ex.run(n_ticks=80)
        log = ex.executed_log()
        check_limits(log["cmd"], start, ex.cfg, times=log["t"], acc=False)  # real clock
        assert ex.fault is None
        # the servo followed: it moved toward the plan, ~2.4 cm in 0.8 s
        assert arm.read_state().ee_pos[0] - start[0] > 0.01
        timing = ex.driver_timing()
        assert timing["command"]["n"] >= 80 and timing["command"]["p99_ms"] < 5.0
    finally:
        arm.close()


@pytest.mark.timeout(240)
def test_realtime_episode_through_the_full_stack(tmp_path):
    from tests.reliability.stack import Stack

    rec = tmp_path / "driver_cmds.npz"
    with Stack(
        tmp_path,
        clock="realtime",
        episodes=1,
        seed=1000,
        name="servo",
        extra_params={
            "robot_sim": {
                "driver": "servo",
                "fault_file": str(tmp_path / "fault.json"),
                "driver_params": {"time_limit_s": 8.0, "meas_noise_m": 0.001, "record_commands": str(rec)},
            }
        },
    ) as s:
        ends = lambda: [m for _, m in s.rec.episodes if m.event == "end"]  # noqa: E731
        assert wait_until(lambda: bool(ends()), 150, 0.1), s.log_text()[-3000:]
        end: EpisodeEvent = ends()[0]
        tele = [m for _, m in s.rec.telemetry["robot_sim"] if "driver_command" in m.latency]
        assert wait_until(lambda: not s.alive("robot_sim"), 30, 0.1)
        log = s.episode_log(0)
    assert end.outcome in ("success", "failure", "timeout"), (end.outcome, end.reason)
    assert end.reason is None and end.metrics["chunks"] >= 5
    cfg = ExecutorConfig()
    check_limits(log.cmd, log.cmd[0, 0:3], cfg, times=log.t, t_start=log.t[0] - 0.01, acc=False)  # real clock
    assert not (tmp_path / "fault.json").exists()  # a clean end leaves no latch
    # the watchdog's figures reach telemetry (and lago status)
    from lago.status import watchdog_line

    assert tele, "no driver timings in robot_sim's telemetry"
    lat = tele[-1].latency
    assert {"driver_read_state", "driver_command", "driver_observe", "driver_advance"} <= set(lat)
    assert 0 <= lat["driver_command"].p50_ms <= lat["driver_command"].p99_ms
    line = watchdog_line(tele[-1].model_dump(mode="json"))
    assert line.startswith("driver watchdog (p50/p99): advance ") and "over budget" in line and "LATCHED" not in line
    with np.load(rec) as z:
        t, cmd = z["t"], z["cmd"]
    assert len(t) == len(log.t)  # every command reached the driver
    # as the driver saw it, against its own clock, over 20 ms windows: within v_max
    j = np.searchsorted(t, t + 0.02)
    ok = j < len(t)
    speed = np.abs(cmd[j[ok], 0:3] - cmd[ok, 0:3]) / (t[j[ok]] - t[ok])[:, None]
    assert speed.max() <= cfg.v_max * 1.02, speed.max()
