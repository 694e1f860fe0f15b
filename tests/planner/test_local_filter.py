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
