import numpy as np
import pytest

from services.planner.collision import Scene
from services.planner.local_filter import local_filter, project_free

BOX = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.05, 0.08, 0.08]}]


def _chunk(a, b, T=16):
    c = np.zeros((T, 10))
    c[:, :3] = a + np.linspace(0, 1, T)[:, None] * (b - a)
    c[:, 3] = 1.0
    c[:, 7] = 1.0
    c[:, 9] = np.linspace(0, 1, T)
    return c


def _collides(sc, p0, P):
    pts = np.vstack([p0, P])
    return sc.polyline_clearance(pts, 0.002).min() < sc.params.r_ee


def test_colliding_chunk_is_fixed():
    sc = Scene(BOX)
    p0 = np.array([0.3, 0.0, 0.3])
    c = _chunk(np.array([0.32, 0.0, 0.3]), np.array([0.68, 0.0, 0.3]))
    assert _collides(sc, p0, c[:, :3])
    r = local_filter(c, p0, sc)
    assert r.changed and r.n_colliding > 0 and r.collision_free and r.detours >= 1
    assert r.chunk.shape == c.shape
    assert not _collides(sc, p0, r.chunk[:, :3])
    assert np.array_equal(r.chunk[:, 3:], c[:, 3:])  # orientation and gripper untouched
    # free actions away from the obstacle are kept
    assert np.array_equal(r.chunk[0], c[0]) and np.array_equal(r.chunk[-1], c[-1])


def test_free_chunk_unchanged():
    sc = Scene(BOX)
    p0 = np.array([0.3, 0.3, 0.3])
    c = _chunk(np.array([0.32, 0.3, 0.3]), np.array([0.68, 0.3, 0.3]))
    r = local_filter(c, p0, sc)
    assert not r.changed and r.n_colliding == 0 and r.collision_free
    assert np.array_equal(r.chunk, c)


def test_chunk_ending_inside_obstacle():
    sc = Scene(BOX)
    p0 = np.array([0.3, 0.0, 0.3])
    c = _chunk(np.array([0.32, 0.0, 0.3]), np.array([0.5, 0.0, 0.3]))
    r = local_filter(c, p0, sc)
    assert r.changed and r.collision_free
    assert sc.signed_distance(r.chunk[-1, :3]) >= sc.params.clearance


def test_project_free_reaches_clearance():
    sc = Scene(BOX + [{"kind": "sphere", "pos": [0.5, 0.3, 0.3], "quat": [1, 0, 0, 0], "size": [0.05]}])
    P = np.array([[0.5, 0.0, 0.3], [0.47, 0.05, 0.33], [0.5, 0.3, 0.31], [0.4, 0.2, 0.3]])
    out = project_free(sc, P, 0.085)
    assert sc.signed_distance(out).min() >= 0.085 - 1e-6


def test_bad_input():
    with pytest.raises(ValueError, match="chunk"):
        local_filter(np.zeros((4, 3)), [0.3, 0, 0.3], Scene([]))
    with pytest.raises(ValueError, match="p_ee"):
        local_filter(np.zeros((4, 10)), [0.3, 0], Scene([]))


PILLAR = [{"kind": "box", "pos": [0.5, 0.0, 0.15], "quat": [1, 0, 0, 0], "size": [0.03, 0.03, 0.15]}]
# a palm reaching 6-14 cm from the TCP along +y when it was measured (orientation identity)
PALM = [{"name": "hand", "a": [0.0, 0.06, 0.0], "b": [0.0, 0.14, 0.0], "radius": 0.02, "rigid": True}]
IDENTITY = np.array([1.0, 0, 0, 0, 1.0, 0])


def _held(pos, rot6d, T=4):
    c = np.zeros((T, 10))
    c[:, :3], c[:, 3:9], c[:, 9] = pos, rot6d, 1.0
    return c


@pytest.mark.parametrize("turning", [False, True])
def test_the_hand_parts_are_checked_at_each_actions_orientation(turning):
    from types import SimpleNamespace

    from services.planner.collision import SceneParams
    from services.planner.local_filter import TurningHand

    sp = SceneParams()
    parts = [SimpleNamespace(**p) for p in PALM]
    sc = Scene(PILLAR, sp, arm=parts)
    hand = TurningHand.build(sc, parts, IDENTITY) if turning else None
    # turned half a turn about z the palm points away from the pillar: the measured pose, which
    # the hand passes on its way, still hits it, and stays checked
    away = local_filter(_held([0.5, -0.15, 0.2], [-1.0, 0, 0, 0, -1.0, 0]), np.array([0.5, -0.15, 0.2]), sc, hand=hand)
    assert away.changed
    # turned a quarter turn the palm points into the pillar, which the measured pose clears
    c = _held([0.65, 0.0, 0.2], [0.0, 1.0, 0, -1.0, 0, 0])
    into = local_filter(c, np.array([0.75, 0.0, 0.2]), sc, hand=hand)  # from a free start
    assert into.changed is turning
    if turning:
        assert into.collision_free
        R = np.repeat(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])[None], 4, axis=0)
        # the turned palm itself is clear of the pillar (its axis points 6-14 cm along -x)
        tip = into.chunk[:, :3] + np.einsum("mij,j->mi", R, [0.0, 0.14, 0.0])
        assert (Scene(PILLAR, sp, build_grid=False).signed_distance(tip) > 0.02).all()
        assert np.array_equal(into.chunk[:, 3:], c[:, 3:])
    # without the orientation, or with no part that turns, there is nothing to turn
    assert TurningHand.build(sc, parts, None) is None
    assert TurningHand.build(sc, [SimpleNamespace(**{**PALM[0], "rigid": False})], IDENTITY) is None


def test_hold_chunk_and_stall_guard():
    from services.planner.local_filter import StallGuard, hold_chunk

    C = np.random.default_rng(0).normal(size=(8, 10))
    pose = np.arange(10.0)
    h = hold_chunk(C, [0.4, 0.1, 0.2], pose)
    assert h.shape == C.shape and (h[:, :3] == [0.4, 0.1, 0.2]).all() and (h[:, 3:] == pose[3:]).all()
    for bad in (None, np.full(10, np.nan), np.zeros(3)):  # no usable pose: the chunk's first action's
        assert (hold_chunk(C, [0.4, 0.1, 0.2], bad)[:, 3:] == C[0, 3:]).all()
    g = StallGuard(2)
    assert [g.step(s) for s in (True, True, True, True, False, True)] == [False, False, True, True, False, False]
    g.reset()
    assert not g.step(True) and not StallGuard(0).step(True)
