"""Safety property of the executor in realtime mode, for arbitrary chunk sequences.

``tests/test_execution.py::test_limits_hold_for_any_chunk`` covers bad chunks answered at once in
stepped mode. This adds what it leaves out: realtime arrival at arbitrary ticks (late, stale,
answering an older request, duplicated, out of order), NaN-free but absurd values (far outside the
workspace, up to the wire bound, huge jumps between consecutive chunks, gripper far outside
[0, 1]), refined trajectories whose ``t0`` lies anywhere, and loop stalls that skip ticks.
Every command must stay inside the workspace box, within the per-axis velocity (0.6 m/s) and
acceleration (3.0 m/s²) limits, with the gripper in [0, 1].
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.clock import ManualTime, RealtimeClock
from common.execution import Executor, ExecutorConfig
from common.trajectory import Trajectory
from tests.test_execution import START, TrackerRobot, check_limits

KINDS = ["far", "bound", "jump", "grip", "traj_far", "traj_shifted", "ok", "none"]


def absurd_chunk(rng: np.random.Generator, kind: str, t: int) -> tuple[np.ndarray | None, Trajectory | None]:
    a = np.tile(np.r_[START, 1.0, 0, 0, 0, 1.0, 0, 0.5], (16, 1))
    if kind == "far":  # finite, inside the wire bound, metres outside the box
        a[:, 0:3] = rng.uniform(-9.9, 9.9, size=(16, 3))
    elif kind == "bound":  # everything at +-the wire bound
        a[:] = rng.choice([-10.0, 10.0], size=(16, 10))
    elif kind == "jump":  # a teleport halfway through the chunk
        a[:8, 0:3] = rng.uniform(-2, 2, 3)
        a[8:, 0:3] = -a[0, 0:3]
    elif kind == "grip":
        a[:, 9] = rng.uniform(-10, 10, 16)
        a[:, 3:9] = rng.uniform(-10, 10, (16, 6))
    elif kind in ("traj_far", "traj_shifted"):
        kp = a.copy()
        kp[:, 0:3] += rng.normal(0, 3.0 if kind == "traj_far" else 0.2, (16, 3))
        kp = np.clip(kp, -9.0, 9.0)
        t0 = t + (int(rng.integers(-20, 20)) if kind == "traj_shifted" else 0)
        return None, Trajectory.from_keypoints(float(t0), kp, kind="cubic")
    elif kind == "ok":
        a[:, 0] += 0.01 * np.arange(16)
    return a, None


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    kinds=st.lists(st.sampled_from(KINDS), min_size=3, max_size=10),
    # answer latency in ticks per request (0 .. past the deadline) and how often to stall the loop
    latencies=st.lists(st.integers(0, 200), min_size=1, max_size=10),
    stall_every=st.integers(50, 400),
)
def test_commands_stay_safe_for_any_chunk_sequence_at_any_arrival(seed, kinds, latencies, stall_every):
    rng = np.random.default_rng(seed)
    mt = ManualTime()
    cfg = ExecutorConfig(mode="realtime")
    clock = RealtimeClock(cfg.dt, cfg.control_hz, spin_s=0.0, time_fn=mt.time, sleep_fn=mt.sleep)
    robot = TrackerRobot()
    ex = Executor(robot, cfg, clock=clock)
    ex.start_episode(0)
    due: list[tuple[int, object, int]] = []  # (tick, request, which answer)
    past: list = []
    i = 0
    for n in range(1500):
        if n % stall_every == stall_every - 1:
            mt.advance(float(rng.uniform(0.0, 0.3)))  # a stall: the loop skips ticks on resync
        ex.run(n_ticks=1)
        for q in ex.pop_requests():
            past.append(q)
            lat = latencies[len(past) % len(latencies)]
            due.append((ex.next_tick + lat, q, i))
            i += 1
            if rng.random() < 0.3:  # a duplicate answer, later
                due.append((ex.next_tick + lat + int(rng.integers(1, 50)), q, i))
            if len(past) > 1 and rng.random() < 0.3:  # an answer to an older request, out of order
                due.append((ex.next_tick + int(rng.integers(0, 50)), past[int(rng.integers(len(past) - 1))], i))
        for item in [d for d in due if d[0] <= ex.next_tick]:
            due.remove(item)
            _, q, k = item
            kind = kinds[k % len(kinds)]
            if kind == "none":
                continue  # never answered: the request is lost at its deadline
            acts, traj = absurd_chunk(rng, kind, q.obs_step)
            assert ex.submit_chunk(q.request_id, q.obs_step, acts, traj, rng.uniform(-1, 1, 3), {}) in (
                "queued",
                "invalid",
                "old",
                "duplicate",
                "unknown",
            )
    cmds = np.array(robot.commands)
    assert len(cmds) > 100
    # check_limits: box, |v| <= 0.6 m/s and |a| <= 3 m/s² per axis between consecutive commands,
    # gripper in [0, 1], orthonormal rot6d, all finite
    # ... in wall time: over the (fake) time between consecutive commands, stalls included
    check_limits(cmds, START, ex.cfg, times=ex.executed_log()["t"])
    c = ex.counters
    assert c["ticks"] == len(cmds)
