"""A pipeline service is SIGKILLed mid-episode (realtime clock): the executor finishes what was
committed, brakes to a hold within its limits, records the gap, and the pipeline resumes within
2 s of the restarted service being back; the episode log keeps every executed step."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from common.execution import FLAG_STARVING
from tests.conftest import wait_until
from tests.reliability.stack import Stack

V_MAX, H = 0.6, 0.01
TOL = 1e-6


def check_command_limits(cmd: np.ndarray, t: np.ndarray) -> None:
    """Per axis, over the wall-clock time between commands (when each was sent): |Δp| <= v_max·Δt,
    and no two commands less than half a period apart. (The acceleration bound is exact on the fake
    clock, tests/test_execution_wallclock.py; on a real one a preempted send stretches an interval
    after the limits were applied.)"""
    p = cmd[:, 0:3]
    dt = np.diff(t)
    assert np.all(dt >= 0.5 * H - 1e-6), dt.min()  # no catch-up burst
    dp = np.diff(p, axis=0)
    assert np.all(np.abs(dp) <= V_MAX * dt[:, None] + TOL), np.max(np.abs(dp) / dt[:, None])
    assert np.isfinite(cmd).all()
    assert (cmd[:, 9] >= 0).all() and (cmd[:, 9] <= 1).all()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("victim", ["inference", "planner", "refiner"])
def test_killed_service_brakes_then_resumes(tmp_path, victim):
    # the first restart waits 2 s: longer than the committed runway (T_p = 16 steps at 10 Hz, at
    # most 1.6 s), so the executor must run out of plan whatever the machine's speed (a service
    # back within the runway leaves no gap to test)
    with Stack(tmp_path, clock="realtime", episodes=2, name=victim, restart_backoff=2.0) as s:
        rec = s.rec

        assert wait_until(lambda: rec.accepted() >= 3, 90, 0.05), "the pipeline did not start:\n" + s.log_text()[-3000:]
        old_pid = s.pid(victim)
        assert old_pid is not None
        st_kill = rec.last_state()
        episode = st_kill.episode
        os.kill(old_pid, signal.SIGKILL)
        t_kill = time.monotonic()

        def new_incarnation():
            return [m for m in rec.telemetry_since(victim, t_kill) if m.pid != old_pid]

        assert wait_until(lambda: bool(new_incarnation()), 60, 0.02), f"{victim} was not restarted"
        # the first telemetry of the new process: it is up (the model is loaded before it runs)
        t_back = next(t for t, m in rec.telemetry[victim] if t >= t_kill and m.pid != old_pid)
        acc_back = rec.accepted()
        assert wait_until(lambda: rec.accepted() > acc_back, 10, 0.01), "the pipeline did not resume"
        t_resume = next(t for t, m in rec.states_since(t_back) if m.counters.get("chunks_accepted", 0) > acc_back)
        resume_s = t_resume - t_back
        st_resume = rec.last_state()
        assert st_resume.episode == episode, "the episode ended before the pipeline resumed"
        # a few more chunks, and one answering a request issued after the kill has taken effect
        # (an accepted chunk waits for its effect step: on a loaded machine, stopping at the
        # acceptance left nothing after the gap to check); then a clean stop (robot_sim writes
        # the episode log)
        wait_until(lambda: rec.accepted() > acc_back + 2, 5, 0.05)
        wait_until(lambda: rec.last_state().active_chunk > st_kill.last_request_id, 10, 0.05)
        assert s.alive("robot_sim")
        s.stop()
        assert not s.alive("robot_sim")
        log = s.episode_log(episode)
    print(f"{victim}: back {t_back - t_kill:.2f} s after the kill, resumed {resume_s:.2f} s after it was back")
    assert resume_s <= 2.0, resume_s

    step, tau, cmd = log.step, log.tau, log.cmd
    chunk, flags = log.chunk, log.flags
    # every executed step is in the log, in order, ten ticks each
    assert np.array_equal(np.unique(step), np.arange(step.max() + 1))
    assert np.all(np.diff(tau) > 0)
    check_command_limits(cmd, log.t)

    # the gap: starving ticks after the kill
    starving = (flags & FLAG_STARVING) != 0
    after_kill = step >= st_kill.step
    gap = np.flatnonzero(starving & after_kill)
    assert gap.size > 0, "the executor never ran out of plan after the kill"
    g0 = gap[0]
    # it finished what was committed: right up to the gap, a chunk accepted before the kill drove it
    acc = log.accepted.astype(bool)
    rid, eff = log.request_id[acc], log.effect[acc]
    before_gap = rid[eff <= tau[g0]]
    assert chunk[g0 - 1] == before_gap.max() >= 0
    assert np.all(chunk[np.flatnonzero(after_kill)[0] : g0] >= 0)
    # the chunk was followed to its end: at least T_a steps past its effect step
    assert tau[g0] >= eff[rid == chunk[g0 - 1]][0] + 8 - 1e-9
    # braked to a hold: the command comes to rest within the gap and stays inside the limits
    g_end = g0
    while g_end + 1 < len(flags) and starving[g_end + 1]:
        g_end += 1
    if g_end - g0 >= 30:  # long enough to brake fully (0.6 m/s at 3 m/s² stops in 20 ticks)
        rest = np.abs(np.diff(cmd[g_end - 5 : g_end + 1, 0:3], axis=0)).max()
        assert rest < 1e-9, rest
    else:
        # the service was back (and re-sent to) before the brake could finish: the gap may only
        # have slowed the command, never sped it up beyond one tick of acceleration
        s0 = np.abs(cmd[g0, 0:3] - cmd[g0 - 1, 0:3])
        s1 = np.abs(cmd[g_end, 0:3] - cmd[g_end - 1, 0:3])
        assert np.all(s1 <= s0 + 3.0 * 0.01**2 + 1e-9), (s0, s1)
    # the gap is recorded, and new chunks drive the robot after it
    assert st_resume.counters["starvation_events"] >= 1
    assert st_resume.counters["starvation_ticks"] >= g_end - g0 + 1
    after = chunk[g_end + 1 :]
    after = after[after >= 0]
    assert after.size, "nothing drove the robot after the gap"
    # the ticks just before the new chunk's effect step interpolate from the old chunk's last
    # action to the new chunk's first and carry the old chunk's id: at most one step of them
    bridge = int(np.argmax(after != chunk[g0 - 1])) if np.any(after != chunk[g0 - 1]) else after.size
    assert bridge < 10, (bridge, after[:20])
    assert after[bridge] > chunk[g0 - 1]
