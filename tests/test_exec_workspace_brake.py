"""The limiter's braking toward the workspace faces (``common.exec_command.limit``), as properties.

A command may only move toward a face as fast as it can still stop before it at a_max, so it
reaches the face at rest instead of being clamped there at speed; motion away from a face or
along it is not slowed, v_max and a_max still hold, and a plant that can accelerate at a_max
and follows the commands' velocity never leaves the box. Seeded, so every run checks the same
cases.
"""

from __future__ import annotations

import numpy as np
import pytest

from common import exec_command
from common.exec_config import ExecutorConfig

_CFG = ExecutorConfig()
LO = np.asarray(_CFG.workspace_lo, dtype=np.float64)
HI = np.asarray(_CFG.workspace_hi, dtype=np.float64)
VM, AM = _CFG.v_max, _CFG.a_max
H = 1.0 / _CFG.control_hz
FAR = 1e3  # a box whose faces never bind: the free-space reference
DTS = (0.5 * H, H, H, 2.0 * H, 3.0 * H)  # the realtime clock's periods vary


def step(p, v, p_des, anchor, dt, lo=LO, hi=HI):
    # through the module, so a replaced limiter is the one tested
    return exec_command.limit(p, v, p_des, anchor, dt, lo, hi, VM, AM)


def corner_hops(rng, n):
    """Targets at the box's corners and beyond them (a hostile chunk's fast diagonal moves)."""
    out = []
    for _ in range(n):
        side = rng.integers(0, 2, 3)
        out.append(np.where(side == 1, HI, LO) + np.where(side == 1, 1.0, -1.0) * rng.uniform(0.0, 0.3, 3))
    return out


def walk(seed, n=600, dt_fixed=None):
    """(dt, p0, v0, p1, v1) of a command stream driven at the box's corners and at random targets."""
    rng = np.random.default_rng(seed)
    p, v = rng.uniform(LO, HI), np.zeros(3)
    targets = corner_hops(rng, 40)
    k = 0
    for _ in range(n):
        if rng.random() < 0.05:  # the next corner, every 0.2 s or so
            k += 1
        r = rng.random()
        if r < 0.7:
            target, anchor = targets[k % len(targets)], targets[k % len(targets)]
        elif r < 0.9:  # a plan moving at up to twice v_max, the command off it
            target = rng.uniform(LO - 0.2, HI + 0.2)
            anchor = target - rng.uniform(-2 * VM, 2 * VM, 3) * H
        else:
            target = anchor = None
        dt = dt_fixed if dt_fixed is not None else float(rng.choice(DTS))
        p1, v1, _ = step(p, v, target, anchor, dt)
        yield dt, p, v, p1, v1
        p, v = p1, v1


@pytest.mark.parametrize("seed", range(6))
def test_no_command_moves_toward_a_face_faster_than_it_can_stop_before_it(seed):
    for dt, p0, v0, p1, v1 in walk(seed):
        room = np.where(v1 > 0, HI - p1, p1 - LO)  # distance left to the face moved toward
        assert np.all(v1 * v1 / (2.0 * AM) <= room + 1e-12), (p1, v1)
        # so the hard clamp never acts: the command moved exactly v·dt
        assert np.allclose(p1, p0 + v1 * dt, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_v_max_and_a_max_still_hold(seed):
    for dt, p0, v0, p1, v1 in walk(seed):
        assert np.all(p1 >= LO) and np.all(p1 <= HI)
        assert np.all(np.abs(v1) <= VM + 1e-12)
        assert np.all(np.abs(v1 - v0) <= AM * dt + 1e-12)


@pytest.mark.parametrize("dt", [0.5 * H, H, 3.0 * H])
def test_a_plan_running_through_a_face_is_followed_to_rest_at_it(dt):
    for i in range(3):
        for side, face in ((1.0, HI[i]), (-1.0, LO[i])):
            # a plan crossing the face at v_max, clipped into the box as the command stream does,
            # and the command on it at full speed
            start = 0.5 * (LO + HI)
            vel = np.zeros(3)
            vel[i] = side * VM

            def plan(t):
                return np.clip(start + vel * t, LO, HI)

            p, v = start.copy(), vel.copy()
            arrived = None
            for n in range(1, 400):
                p1, v1, _ = step(p, v, plan(n * dt), plan((n - 1) * dt), dt)
                if arrived is None and p1[i] == face:
                    arrived = v1[i]
                p, v = p1, v1
            assert arrived is not None, (i, side)
            assert abs(arrived) <= AM * dt + 1e-12, (i, side, arrived)  # the last sliver of the stop
            assert v[i] == 0.0 and p[i] == face


@pytest.mark.parametrize("seed", range(4))
def test_moving_away_from_a_face_or_along_it_is_not_slowed(seed):
    rng = np.random.default_rng(seed)
    mid_lo, mid_hi = LO + 0.1, HI - 0.1  # the other axes far enough from their faces not to brake
    for _ in range(300):
        i = int(rng.integers(0, 3))
        side = 1.0 if rng.random() < 0.5 else -1.0  # the face: hi or lo
        face = HI[i] if side > 0 else LO[i]
        p0 = rng.uniform(mid_lo, mid_hi)
        p0[i] = face - side * rng.uniform(0.0, 0.002)  # at the face or within 2 mm of it
        v0 = rng.uniform(-VM, VM, 3) * 0.5
        v0[i] = -side * rng.uniform(0.0, VM)  # moving away from it (or at rest)
        dt = float(rng.choice(DTS))
        v_plan = rng.uniform(-VM, VM, 3)
        v_plan[i] = -side * rng.uniform(0.0, VM)  # the plan moves away too
        anchor = p0 + rng.uniform(-0.01, 0.01, 3)
        anchor[i] = p0[i]
        p_des = anchor + v_plan * dt
        p1, v1, f1 = step(p0, v0, p_des, anchor, dt)
        p_free, v_free, f_free = step(p0, v0, p_des, anchor, dt, -FAR * np.ones(3), FAR * np.ones(3))
        assert np.allclose(v1, v_free, rtol=0.0, atol=1e-12), (i, side, v1, v_free)
        assert np.allclose(p1, p_free, rtol=0.0, atol=1e-12)
        assert f1 == f_free


class _Plant:
    """A point mass per axis that can accelerate at a_max and follows the command's velocity
    (constant acceleration over each period: the fastest change its bound allows)."""

    def __init__(self, x):
        self.x = np.array(x, dtype=np.float64)
        self.xd = np.zeros(3)

    def follow(self, v_cmd, dt, samples=8):
        u = np.clip((v_cmd - self.xd) / dt, -AM, AM)
        s = np.linspace(dt / samples, dt, samples)[:, None]
        path = self.x + self.xd * s + 0.5 * u * s * s  # every position in between, not only the last
        self.x = path[-1].copy()
        self.xd = self.xd + u * dt
        return path


@pytest.mark.parametrize("seed", range(6))
def test_a_double_integrator_following_the_commands_never_leaves_the_box(seed):
    dt = (0.5 * H, H, 2.0 * H)[seed % 3]
    plant = None
    worst = 0.0
    for _, p0, v0, p1, v1 in walk(seed, dt_fixed=dt):
        if plant is None:
            plant = _Plant(p0)
        path = plant.follow(v1, dt)
        worst = max(worst, float(np.max(np.maximum(LO - path, 0.0) + np.maximum(path - HI, 0.0))))
        # it keeps up: a command's velocity never changes faster than the plant can follow
        assert np.allclose(plant.xd, v1, rtol=0.0, atol=1e-9)
    assert worst <= 1e-9, worst
