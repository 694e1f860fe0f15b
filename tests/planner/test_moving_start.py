"""Planning from a moving start (a splice onto a committed plan): on a fixed-seed set of scenes
whose start heads for the goal through obstacles, the planner succeeds about as often as from
rest, and every plan keeps the clearance, respects the limits and starts in the given state."""

import numpy as np
import pytest

from lago.bench.planner import make_scene_set
from services.planner.collision import Scene, SceneParams
from services.planner.ego import Limits, plan

SP = SceneParams(r_ee=0.09, s_m=0.03)  # the deployed hand sphere and margin
LIM = Limits()


@pytest.fixture(scope="module")
def results():
    out = []
    for prob in make_scene_set(16, seed=5, params=SP, classes=("moving",)):
        scene = Scene(prob["obstacles"], SP)
        res = plan(prob["start"], prob["goal"], scene, start_v=prob["start_v"], start_a=prob["start_a"], limits=LIM)
        out.append((prob, scene, res))
    return out


def test_success_rate(results):
    ok = [res.success for _, _, res in results]
    assert np.mean(ok) >= 14 / 16, [res.reason for _, _, res in results]


def test_every_success_is_safe_and_starts_in_the_given_state(results):
    for prob, scene, res in results:
        if not res.success:
            continue
        sp = res.spline
        t = np.linspace(0.0, sp.duration, int(np.ceil(sp.duration * LIM.v_max / 0.002)) + 8 * sp.ctrl.shape[0])
        x, v, a = sp.evaluate(t), sp.evaluate(t, 1), sp.evaluate(t, 2)
        assert float(np.min(scene.signed_distance(x))) >= SP.clearance - 1e-6
        assert np.max(np.abs(v)) <= LIM.v_max * (1 + 1e-3)
        assert np.max(np.abs(a)) <= LIM.a_max * (1 + 1e-3)
        assert np.allclose(x[0], prob["start"], atol=1e-9)
        assert np.allclose(v[0], prob["start_v"], atol=1e-6)
        assert np.allclose(a[0], prob["start_a"], atol=1e-6)
        assert np.allclose(res.positions[0], prob["start"], atol=1e-9)
        assert np.linalg.norm(x[-1] - prob["goal"]) <= 0.01
        assert np.allclose(v[-1], 0.0, atol=1e-6)


def test_a_start_heading_into_an_obstacle_brakes_and_goes_round():
    # 0.4 m/s straight at a wall 6 cm beyond the clearance; the goal behind it
    wall = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.06, 0.02, 0.06]}]
    scene = Scene(wall, SP)
    p0 = np.array([0.5, -(0.02 + SP.clearance + 0.06), 0.3])
    v0 = np.array([0.0, 0.4, 0.0])
    res = plan(p0, np.array([0.5, 0.3, 0.3]), scene, start_v=v0, start_a=np.array([0.0, 1.0, 0.0]), limits=LIM)
    assert res.success, res.reason
    assert res.min_clearance >= SP.clearance - 1e-6
    assert np.allclose(res.velocity_at(0.0), v0, atol=1e-6)


def test_finite_moving_starts_never_raise():
    scene = Scene([{"kind": "sphere", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.05]}], SP)
    rng = np.random.default_rng(0)
    for _ in range(4):
        v0 = rng.uniform(-2, 2, 3)  # beyond the limits: clipped, never an exception
        a0 = rng.uniform(-10, 10, 3)
        res = plan(np.array([0.5, -0.25, 0.3]), np.array([0.5, 0.25, 0.3]), scene, start_v=v0, start_a=a0, limits=LIM)
        assert isinstance(res.success, bool) and isinstance(res.reason, str)
