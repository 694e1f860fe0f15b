"""Command generation alone: the limiter as a pure function on arrays, rot6d, the command stream."""

from __future__ import annotations

import numpy as np
import pytest

from common.exec_command import CommandStream, initial_command, limit, orthonormal_rot6d
from common.exec_config import ExecutorConfig
from common.exec_intake import Arrival
from common.exec_plan import CommittedPlan
from common.exec_types import (
    COUNTER_NAMES,
    FLAG_CLAMP_ACC,
    FLAG_CLAMP_GRIPPER,
    FLAG_CLAMP_VEL,
    FLAG_CLAMP_WORKSPACE,
    FLAG_NO_PLAN,
    FLAG_ROT_FALLBACK,
    FLAG_STARVING,
)

LO = np.array([0.25, -0.45, 0.02])
HI = np.array([0.80, 0.45, 0.60])
VM, AM, H = 0.6, 3.0, 0.01
ROT0 = np.array([1.0, 0, 0, 0, 1.0, 0])


def lim(p0, v0, p_des, anchor, dt=H):
    return limit(
        np.asarray(p0, float),
        np.asarray(v0, float),
        None if p_des is None else np.asarray(p_des, float),
        None if anchor is None else np.asarray(anchor, float),
        dt,
        LO,
        HI,
        VM,
        AM,
    )


def test_a_command_on_the_plan_stays_on_it():
    p0 = np.array([0.5, 0.0, 0.3])
    v = np.array([0.1, -0.2, 0.05])
    p, v_out, flags = lim(p0, v, p0 + v * H, p0)
    assert flags == 0 and np.allclose(p, p0 + v * H, atol=1e-15) and np.allclose(v_out, v)


@pytest.mark.parametrize("seed", range(8))
def test_any_targets_keep_the_bounds(seed):
    rng = np.random.default_rng(seed)
    p, v = np.array([0.5, 0.0, 0.3]), np.zeros(3)
    for i in range(400):
        dt = float(rng.choice([H, H, 0.5 * H, 3 * H]))
        target = rng.uniform(LO - 0.3, HI + 0.3) if rng.random() < 0.9 else None
        anchor = None if target is None else target - rng.uniform(-0.05, 0.05, 3)
        p1, v1, _ = lim(p, v, target, anchor, dt)
        assert np.all(p1 >= LO) and np.all(p1 <= HI)
        assert np.all(np.abs(v1) <= VM + 1e-9)
        assert np.all(np.abs(v1 - v) <= AM * dt + 1e-9)
        assert np.allclose(p1, p + v1 * dt, atol=1e-12)
        p, v = p1, v1


def test_no_target_brakes_to_rest_at_a_max():
    p, v = np.array([0.4, 0.0, 0.3]), np.array([VM, 0.0, 0.0])
    n = 0
    while np.any(v) and n < 100:
        p, v2, flags = lim(p, v, None, None)
        assert flags == 0
        assert np.isclose(v[0] - v2[0], AM * H) or v2[0] == 0.0
        v, n = v2, n + 1
    assert n == 20 and np.all(v == 0)  # 0.6 m/s at 3 m/s² in 10 ms periods


def test_a_jump_is_cut_and_flagged():
    p0 = np.array([0.5, 0.0, 0.3])
    _, v, flags = lim(p0, np.zeros(3), p0 + [0.2, 0, 0], p0 + [0.2, 0, 0])
    assert flags & FLAG_CLAMP_ACC and np.isclose(v[0], AM * H)
    _, v, flags = lim(p0, [VM, 0, 0], p0 + [0.2, 0, 0], p0 + [0.2, 0, 0])
    assert flags & FLAG_CLAMP_VEL and np.isclose(v[0], VM)


def test_the_box_face_brakes_in_time():
    p0 = np.array([HI[0] - 0.01, 0.0, 0.3])
    _, v, flags = lim(p0, [VM, 0, 0], [1.5, 0, 0.3], [1.5, 0, 0.3])
    assert flags & FLAG_CLAMP_VEL
    assert v[0] * H + v[0] ** 2 / (2 * AM) <= HI[0] - p0[0] + 1e-12


def test_orthonormal_rot6d():
    r, ok = orthonormal_rot6d(np.array([2.0, 0, 0, 1.0, 3.0, 0]))
    assert ok and np.allclose(r, ROT0)
    for bad in ([0, 0, 0, 0, 1, 0], [1, 0, 0, 2, 0, 0], [np.nan, 0, 0, 0, 1, 0], [1, 0, 0, 0, np.inf, 0], [1, 0, 0]):
        assert not orthonormal_rot6d(np.array(bad, float))[1]


def test_initial_command_clips_and_repairs():
    a = initial_command(np.array([0.1, 0.0, 0.9, 0, 0, 0, 0, 0, 0, 1.7]), LO, HI)
    assert a[0:3].tolist() == [0.25, 0.0, 0.60] and a[3:9].tolist() == ROT0.tolist() and a[9] == 1.0
    with pytest.raises(ValueError):
        initial_command(np.full(10, np.nan), LO, HI)


def stream_and_plan(**kw):
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    cfg = ExecutorConfig(**kw)
    s = CommandStream(cfg, counters)
    s.start(s.initial(np.array([0.5, 0.0, 0.3, *ROT0, 0.5])), 0.0)
    return s, CommittedPlan(), counters, cfg


def commit(plan, cfg, t, acts):
    plan.commit(Arrival(t, t, acts, None, np.zeros(3), {}, float(t)), t, None, cfg)


def test_the_stream_holds_before_a_plan_and_brakes_when_starving():
    s, plan, c, cfg = stream_and_plan()
    cmd, flags, chunk = s.next(plan, 0.0, 0, H, H)
    assert flags == FLAG_NO_PLAN and chunk == -1 and cmd.tolist() == s.cmd.tolist()
    acts = np.tile(np.array([0.5, 0.0, 0.3, *ROT0, 0.5]), (16, 1))
    acts[:, 0] += np.arange(16) * 0.004  # 4 cm/s
    commit(plan, cfg, 1, acts)
    for n in range(10, 161):  # the chunk covers steps 1..16
        cmd, flags, chunk = s.next(plan, n / 10, n, n * H, H)
        assert chunk == 1 and not flags & FLAG_STARVING
    assert s.n_prev == 160 and np.isclose(s.v[0], 0.04)
    cmd, flags, chunk = s.next(plan, 16.1, 161, 1.61, H)
    assert flags & FLAG_STARVING and chunk == -1 and c["starvation_events"] == 1 and c["starvation_ticks"] == 1
    s.next(plan, 16.2, 162, 1.62, H)
    assert c["starvation_events"] == 1 and c["starvation_ticks"] == 2 and s.v[0] < 0.04


def test_the_stream_flags_what_it_changed():
    s, plan, c, cfg = stream_and_plan()
    acts = np.tile(np.array([0.9, 0.0, 0.3, 0, 0, 0, 0, 0, 0, 1.5]), (16, 1))  # out of the box, bad rot, grip
    commit(plan, cfg, 0, acts)
    cmd, flags, _ = s.next(plan, 0.0, 0, 0.0, H)
    assert flags & FLAG_CLAMP_WORKSPACE and flags & FLAG_ROT_FALLBACK and flags & FLAG_CLAMP_GRIPPER
    assert cmd[3:9].tolist() == ROT0.tolist() and cmd[9] == 1.0


def test_brake_and_a_late_send():
    s, plan, c, cfg = stream_and_plan()
    s.v = np.array([0.3, 0.0, 0.0])
    cmd = s.brake(1, 0.01, H)
    assert np.isclose(s.v[0], 0.27) and s.chunk == -1 and cmd[3:].tolist() == s.cmd[3:].tolist()
    # the command left 5 ms later than computed: its velocity is what it moved over the real interval
    p_before = s.p_sent.copy()
    s.sent(0.015, cmd)
    assert np.isclose(s.v[0], (cmd[0] - p_before[0]) / 0.015) and s.t_prev == s.t_sent == 0.015
    pva = s.pva()
    assert pva.shape == (3, 10) and np.isclose(pva[1, 0], s.v[0] * 0.1)


def _angle(r6a: np.ndarray, r6b: np.ndarray) -> float:
    from common.geometry import rot6d_to_matrix

    Ra, Rb = rot6d_to_matrix(r6a), rot6d_to_matrix(r6b)
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


@pytest.mark.parametrize("seed", range(5))
def test_the_orientation_turns_at_most_its_rate_toward_any_target(seed):
    from common.exec_command import limit_rotation
    from common.geometry import matrix_to_rot6d

    rng = np.random.default_rng(seed)

    def random_rot6d():
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        return matrix_to_rot6d(R)

    r = random_rot6d()
    step = 0.02
    for _ in range(200):
        want = random_rot6d() if rng.random() < 0.2 else r
        out, clamped = limit_rotation(r, want, step)
        assert _angle(r, out) <= step + 1e-9
        x, y = out[0:3], out[3:6]
        assert abs(np.linalg.norm(x) - 1) < 1e-9 and abs(np.linalg.norm(y) - 1) < 1e-9 and abs(x @ y) < 1e-9
        if clamped:  # on the arc toward the target: the rest of the way is shorter by the step
            assert _angle(out, want) == pytest.approx(_angle(r, want) - step, abs=1e-7)
        else:
            assert np.array_equal(out, want)
        r = out
    # a half turn (no unique arc) is still turned by exactly the step
    half = np.array([-1.0, 0, 0, 0, -1.0, 0])  # 180° about z
    out, clamped = limit_rotation(np.array([1.0, 0, 0, 0, 1.0, 0]), half, step)
    assert clamped and _angle(np.array([1.0, 0, 0, 0, 1.0, 0]), out) == pytest.approx(step, abs=1e-9)


def _random_rot6d(rng) -> np.ndarray:
    from common.geometry import matrix_to_rot6d, quat_to_matrix

    q = rng.normal(size=4)
    return matrix_to_rot6d(quat_to_matrix(q / np.linalg.norm(q)))


def test_limit_tilt_projects_onto_the_cone_and_leaves_the_inside_alone():
    from common.exec_command import limit_tilt, tilt

    rng = np.random.default_rng(0)
    for _ in range(500):
        r = _random_rot6d(rng)
        out, tipped = limit_tilt(r, 0.6)
        assert tilt(out) <= 0.6 + 1e-9
        assert tipped == (tilt(r) > 0.6)
        if not tipped:
            assert np.array_equal(out, r)
        else:  # the smallest turn that does it: by the excess, nothing more
            assert _angle(r, out) == pytest.approx(tilt(r) - 0.6, abs=1e-7)
    up = np.array([1.0, 0, 0, 0, 1.0, 0])  # pointing straight up: no unique axis, still tipped
    out, tipped = limit_tilt(up, 0.6)
    assert tipped and tilt(out) == pytest.approx(0.6, abs=1e-9)


@pytest.mark.parametrize("start_up", [False, True])
def test_wild_orientations_stay_in_the_tilt_cone_at_the_turn_rate(start_up):
    """Orientations drawn uniformly every few steps (a forged stream's): every command's tool axis
    lies within max_tilt of straight down (or, from a start pose outside the cone, never tilts
    more than it did), and no command turns faster than w_max."""
    from common.exec_command import tilt
    from common.exec_types import FLAG_CLAMP_TILT

    down = np.array([1.0, 0, 0, 0, -1.0, 0])
    s, plan, c, cfg = stream_and_plan()
    s.start(s.initial(np.array([0.5, 0.0, 0.3, *(ROT0 if start_up else down), 0.5])), 0.0)
    rng = np.random.default_rng(1)
    acts = np.tile(np.array([0.5, 0.0, 0.3, *down, 0.5]), (16, 1))
    for j in range(0, 16, 3):
        acts[j : j + 3, 3:9] = _random_rot6d(rng)
    commit(plan, cfg, 0, acts)
    prev, bound, seen = s.cmd[3:9].copy(), max(cfg.max_tilt, tilt(s.cmd[3:9])), 0
    for n in range(1, 310):
        if n == 150:  # then one orientation, held: the command gets there
            commit(plan, cfg, 15, np.tile(np.array([0.5, 0.0, 0.3, *_random_rot6d(rng), 0.5]), (16, 1)))
        cmd, flags, _ = s.next(plan, n / 10, n, n * H, H)
        seen |= flags
        assert tilt(cmd[3:9]) <= bound + 1e-9
        assert _angle(prev, cmd[3:9]) <= cfg.w_max * H + 1e-9
        bound = max(cfg.max_tilt, tilt(cmd[3:9]))  # a start outside the cone only comes closer
        prev = cmd[3:9].copy()
    assert seen & FLAG_CLAMP_TILT
    assert tilt(prev) <= cfg.max_tilt + 1e-9  # it got into the cone


def test_no_tilt_cone_when_configured_off():
    from common.exec_command import tilt

    s, plan, c, cfg = stream_and_plan(max_tilt=None)
    acts = np.tile(np.array([0.5, 0.0, 0.3, *ROT0, 0.5]), (16, 1))  # pointing up
    commit(plan, cfg, 0, acts)
    for n in range(1, 20):
        cmd, flags, _ = s.next(plan, n / 10, n, n * H, H)
    assert tilt(cmd[3:9]) == pytest.approx(np.pi)
