"""push_out: the goal moved out of the clearance with several obstacles near it."""

import numpy as np
import pytest

from services.planner.collision import Scene, SceneParams
from services.planner.ego import EgoParams, push_out

SP = SceneParams(r_ee=0.09, s_m=0.03)
C = SP.clearance + EgoParams().clearance_extra + 0.005  # the target plan() asks for


def _spheres(centres, r):
    return Scene([{"kind": "sphere", "pos": list(c), "quat": [1, 0, 0, 0], "size": [r]} for c in centres], SP)


@pytest.mark.parametrize("dx", [0.0, 0.01])
def test_two_obstacles_converge_to_a_free_point_within_a_few_cm(dx):
    # the goal between two spheres: a step away from one enters the other's clearance (the
    # gradient steps zig-zag); a point about 4 cm off the line between them is free
    scene = _spheres([(0.32, 0.0, 0.3), (0.68, 0.0, 0.3)], 0.05)
    g = np.array([0.5 + dx, 0.0, 0.3])
    assert float(scene.signed_distance(g)) < C
    q = push_out(scene, g, C, 0.05)
    assert q is not None
    assert float(scene.signed_distance(q)) >= C - 1e-6
    assert bool(scene.in_workspace(q[None])[0])
    # the nearest free point is sqrt(C^2 - ...) off the axis: about 4.3 cm here
    free_r = np.sqrt((0.05 + C) ** 2 - (0.18 - abs(dx)) ** 2) if abs(dx) < 0.18 else 0.0
    assert np.linalg.norm(q - g) <= min(0.05, np.hypot(free_r, dx) + 0.01)


def test_one_obstacle_is_a_single_step_along_the_normal():
    scene = _spheres([(0.5, 0.0, 0.3)], 0.05)
    g = np.array([0.5, 0.0, 0.3 + 0.05 + C - 0.02])
    q = push_out(scene, g, C, 0.05)
    assert q is not None and abs(float(scene.signed_distance(q)) - C) < 2e-3
    assert np.allclose(q[:2], g[:2], atol=1e-4) and q[2] > g[2]


def test_an_enclosed_goal_is_flagged():
    # six spheres around the goal, none leaving a free point within reach
    g = np.array([0.5, 0.0, 0.3])
    d = 0.15
    centres = [g + s * d * e for e in np.eye(3) for s in (-1, 1)]
    scene = _spheres(centres, 0.05)
    assert push_out(scene, g, C, 0.05) is None


def test_a_free_goal_is_kept_and_far_pushes_are_refused():
    scene = _spheres([(0.5, 0.0, 0.3)], 0.05)
    g = np.array([0.5, 0.3, 0.3])
    assert np.array_equal(push_out(scene, g, C, 0.05), g)
    # the goal deep inside the clearance: the free point is farther than max_push
    assert push_out(scene, np.array([0.5, 0.0, 0.3 + 0.06]), C, 0.05) is None
    assert push_out(scene, np.array([0.5, 0.0, 0.3 + 0.06]), C, 0.0) is None


def test_plan_reaches_a_goal_between_two_obstacles():
    from services.planner.ego import plan

    scene = _spheres([(0.32, 0.0, 0.3), (0.68, 0.0, 0.3)], 0.05)
    g = np.array([0.5, 0.0, 0.3])
    res = plan(np.array([0.5, -0.3, 0.35]), g, scene)
    assert res.success, res.reason
    assert np.linalg.norm(res.goal - g) <= 0.05
    assert float(scene.signed_distance(res.goal)) >= SP.clearance
