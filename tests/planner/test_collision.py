import numpy as np
import pytest

from services.planner.collision import Scene, SceneParams, parse_obstacles
from tests.planner import SPHERE_5CM

OBS = [
    {"kind": "box", "pos": [0.5, 0.1, 0.3], "quat": [0.9, 0.1, 0.3, -0.2], "size": [0.05, 0.08, 0.03]},
    {"kind": "sphere", "pos": [0.4, -0.2, 0.2], "quat": [1, 0, 0, 0], "size": [0.06]},
    {"kind": "cylinder", "pos": [0.65, -0.1, 0.4], "quat": [0.7, 0.7, 0.0, 0.0], "size": [0.04, 0.1]},
    {"kind": "capsule", "pos": [0.6, 0.25, 0.15], "quat": [0.8, 0.0, 0.6, 0.0], "size": [0.03, 0.07]},
]


@pytest.fixture(scope="module")
def scene():
    return Scene(OBS, SPHERE_5CM)


def test_sdf_matches_fcl_distance(scene):
    rng = np.random.default_rng(0)
    pts = rng.uniform(scene.lo, scene.hi, size=(200, 3))
    d = scene.signed_distance(pts)
    checked = 0
    for p, dp in zip(pts, d):
        if dp > 0.01:  # FCL reports separation distance only for disjoint shapes
            assert abs(scene.fcl_distance(p, 1e-6) - dp) < 2e-3
            checked += 1
    assert checked > 100


def test_sdf_negative_inside():
    sc = Scene(OBS)
    centres = np.array([o["pos"] for o in OBS], float)
    assert np.all(sc.signed_distance(centres) < 0)
    each = sc.signed_distance_each(centres)
    assert each.shape == (4, 4)
    assert np.allclose(np.min(each, axis=1), sc.signed_distance(centres))


def test_segment_collides_agrees_with_dense_sampling(scene):
    rng = np.random.default_rng(1)
    r = scene.params.r_ee
    agree = 0
    for _ in range(150):
        a, b = rng.uniform(scene.lo, scene.hi, size=(2, 3))
        dmin = scene.polyline_clearance(np.stack([a, b]), 0.001)[0]
        if abs(dmin - r) < 3e-3:
            continue  # too close to call for the sampled reference
        assert scene.segment_collides(a, b) == (dmin < r)
        assert scene.line_of_sight(a, b) == (dmin >= r)
        agree += 1
    assert agree > 100


def test_degenerate_segment_is_sphere(scene):
    c = np.array(OBS[1]["pos"], float)
    assert scene.segment_collides(c + [0.0, 0.0, 0.1], c + [0.0, 0.0, 0.1])  # 0.1 < 0.06 + 0.05
    assert not scene.segment_collides(c + [0.0, 0.0, 0.12], c + [0.0, 0.0, 0.12])


def test_grid_inflation(scene):
    g = scene.grid
    assert g.inflation == pytest.approx(0.08)
    idx = np.argwhere(np.ones(g.shape, bool))[::37]
    centres = g.index_to_world(idx)
    occ = g.occupied[idx[:, 0], idx[:, 1], idx[:, 2]]
    assert np.array_equal(occ, scene.signed_distance(centres) < 0.08)
    assert g.occupied.any() and not g.occupied.all()
    assert g.blocked_padded.shape == tuple(n + 2 for n in g.shape)
    assert g.blocked_padded[0].all() and g.blocked_padded[-1].all()


def test_empty_scene():
    sc = Scene([])
    assert np.isinf(sc.signed_distance(np.zeros((3, 3)))).all()
    assert not sc.segment_collides([0.3, 0, 0.3], [0.7, 0, 0.3])
    assert not sc.grid.occupied.any()


def test_distance_gradient_points_away(scene):
    p = np.array(OBS[1]["pos"], float) + [0.1, 0.0, 0.0]
    d, g = scene.distance_gradient(p[None])
    assert d[0] == pytest.approx(0.04, abs=1e-6)
    assert np.allclose(g[0], [1, 0, 0], atol=1e-4)


@pytest.mark.parametrize(
    "bad",
    [
        {"kind": "cone", "pos": [0, 0, 0], "size": [1]},
        {"kind": "box", "pos": [0, 0], "size": [1, 1, 1]},
        {"kind": "box", "pos": [0, 0, 0], "size": [1, 1]},
        {"kind": "sphere", "pos": [0, 0, 0], "size": [-1]},
        {"kind": "sphere", "pos": [0, 0, np.nan], "size": [1]},
        {"kind": "sphere", "pos": [0, 0, 0], "quat": [0, 0, 0, 0], "size": [1]},
    ],
)
def test_bad_obstacles_raise(bad):
    with pytest.raises(ValueError, match="obstacles\\[0\\]"):
        parse_obstacles([bad])


def test_bad_params_raise():
    with pytest.raises(ValueError, match="resolution"):
        SceneParams(resolution=0)
    with pytest.raises(ValueError, match="lo/hi"):
        SceneParams(lo=(1, 1, 1), hi=(0, 0, 0))
    with pytest.raises(ValueError, match="points"):
        Scene([]).signed_distance(np.zeros((2, 2)))


def test_distance_gradient_on_ridge():
    sc = Scene([{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.05, 0.08, 0.08]}])
    d, g = sc.distance_gradient(np.array([[0.5, 0.0, 0.3]]))  # centre: central differences cancel
    assert d[0] == pytest.approx(-0.05)
    assert np.linalg.norm(g[0]) == pytest.approx(1.0)
    assert sc.signed_distance(np.array([0.5, 0.0, 0.3]) + 0.01 * g[0]) > d[0]
