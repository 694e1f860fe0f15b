"""The arm beyond the hand in the planner's collision model (``Scene(..., arm=parts)``).

Properties, each against a brute-force check on the capsules themselves: the spheres cover the
capsules; a TCP position the scene calls clear keeps every part of every capsule clear by the
safety margin; the swept-sphere test and the grid see a part the hand sphere misses; a plan
around a pillar keeps the forearm clear of it where the hand sphere alone does not.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.planner.collision import Scene, SceneParams, WorkCapExceeded, arm_spheres
from services.planner.ego import plan

# a pillar standing on the table, like the tasks' obstacle
PILLAR = [{"kind": "box", "pos": [0.50, 0.0, 0.15], "quat": [1, 0, 0, 0], "size": [0.03, 0.03, 0.15]}]
# a forearm trailing 0.35 m back towards the base and 0.2 m up from the TCP, and a wrist above it
FOREARM = [
    {"a": [-0.40, 0.0, 0.15], "b": [-0.08, 0.0, 0.21], "radius": 0.055},
    {"a": [0.0, 0.0, 0.16], "b": [0.0, 0.0, 0.26], "radius": 0.05},
]


def _capsule_points(parts, n_axis=40, n_ring=12, rng=None):
    """Points on the surfaces of the capsules (offsets from the TCP) and the radius of each."""
    pts = []
    for p in parts:
        a, b, r = np.asarray(p["a"], float), np.asarray(p["b"], float), float(p["radius"])
        u = (b - a) / np.linalg.norm(b - a)
        e1 = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        for t in np.linspace(0, 1, n_axis):
            c = a + t * (b - a)
            for ang in np.linspace(0, 2 * np.pi, n_ring, endpoint=False):
                pts.append(c + r * (np.cos(ang) * e1 + np.sin(ang) * e2))
        for end, sgn in ((a, -1.0), (b, 1.0)):  # the caps
            for d in np.random.default_rng(0).normal(size=(30, 3)):
                d /= np.linalg.norm(d)
                if sgn * (d @ u) >= 0:
                    pts.append(end + r * d)
    return np.array(pts)


def test_spheres_cover_the_capsules_and_skip_what_the_hand_sphere_holds():
    offs, rads = arm_spheres(FOREARM, r_ee=0.09)
    surf = _capsule_points(FOREARM)
    inside = np.linalg.norm(surf[:, None, :] - offs[None], axis=2) <= rads[None] + 1e-9
    assert inside.any(axis=1).all()
    # a part entirely inside the hand sphere adds nothing
    offs, rads = arm_spheres([{"a": [0, 0, 0.01], "b": [0, 0, 0.03], "radius": 0.02}], r_ee=0.09)
    assert offs.shape == (0, 3) and rads.shape == (0,)


@pytest.mark.parametrize(
    "sp",
    [SceneParams(), SceneParams(r_ee=0.08, s_m=0.0, arm_margin=0.02)],  # the planner's; the policy filter's
    ids=["planner", "filter_arm_margin"],
)
def test_a_position_called_clear_keeps_every_part_clear_by_the_margin(sp):
    sc = Scene(PILLAR, sp, arm=FOREARM, build_grid=False)
    bare = Scene(PILLAR, sp, build_grid=False)
    surf = _capsule_points(FOREARM)
    rng = np.random.default_rng(1)
    tcp = rng.uniform([0.3, -0.3, 0.05], [0.8, 0.3, 0.45], size=(400, 3))
    d = sc.signed_distance(tcp)
    assert np.all(d <= bare.signed_distance(tcp) + 1e-12)  # the arm only ever takes clearance away
    clear = d >= sp.clearance
    assert clear.sum() > 50 and (~clear).sum() > 50
    for p in tcp[clear]:
        assert bare.signed_distance(p + surf).min() >= sp.s_m + sp.arm_margin - 1e-9
    if sp.arm_margin > 0:  # the margin takes clearance from the arm's parts only
        no_margin = Scene(PILLAR, dataclasses.replace(sp, arm_margin=0.0), arm=FOREARM, build_grid=False)
        d0 = no_margin.signed_distance(tcp)
        assert np.all(d <= d0 + 1e-12) and np.any(d < d0 - 0.01)
        assert np.all(d <= bare.signed_distance(tcp) + 1e-12)
    # and the cross-check through FCL agrees with the analytic distance
    for p in tcp[:20]:
        assert sc.fcl_distance(p, 0.0) == pytest.approx(float(sc.signed_distance(p)), abs=2e-3)


def test_swept_sphere_and_grid_see_the_forearm():
    sp = SceneParams()
    sc = Scene(PILLAR, sp, arm=FOREARM)
    bare = Scene(PILLAR, sp)
    # the hand passes 0.2 m beyond the pillar and 0.2 m above its top: clear for the hand alone,
    # but the forearm trailing back towards the base sweeps through the pillar
    p0, p1 = np.array([0.75, -0.25, 0.12]), np.array([0.75, 0.25, 0.12])
    assert bare.line_of_sight(p0, p1)
    assert not sc.line_of_sight(p0, p1)
    mid = np.array([[0.75, 0.0, 0.12]])
    assert bare.grid.is_free(mid)[0] and not sc.grid.is_free(mid)[0]
    assert len(sc) == len(bare) == 1  # still one obstacle


def test_a_plan_keeps_the_forearm_clear():
    sp = SceneParams()
    sc = Scene(PILLAR, sp, arm=FOREARM)
    start, goal = np.array([0.75, -0.25, 0.12]), np.array([0.75, 0.25, 0.12])
    r = plan(start, goal, sc)
    assert r.success, r.reason
    t = np.linspace(0.0, r.duration, 400)
    x = r.position_at(t)
    bare = Scene(PILLAR, sp, build_grid=False)
    surf = _capsule_points(FOREARM, n_axis=20, n_ring=8)
    worst = min(bare.signed_distance(p + surf).min() for p in x)
    assert worst >= 0.0, f"the forearm entered the pillar by {-worst:.3f} m"


def test_too_many_arm_spheres_is_refused_before_the_work():
    long_arm = [{"a": [-1.4, 0, 0.1], "b": [1.4, 0, 0.1], "radius": 0.01}]
    with pytest.raises(WorkCapExceeded) as exc:
        Scene(PILLAR, SceneParams(), arm=long_arm)
    assert exc.value.cap == "arm_spheres"
    with pytest.raises(ValueError):
        Scene(PILLAR, SceneParams(), arm=[{"a": [0, 0, np.nan], "b": [0, 0, 0.2], "radius": 0.05}])


def test_obstacles_times_arm_spheres_is_capped():
    many = [
        {"kind": "sphere", "pos": [0.3 + 0.008 * i, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.01]} for i in range(60)
    ]
    offs, _ = arm_spheres(FOREARM, SceneParams().r_ee)
    assert 60 * (1 + len(offs)) > SceneParams().max_obstacle_copies
    with pytest.raises(WorkCapExceeded) as exc:
        Scene(many, SceneParams(), arm=FOREARM)
    assert exc.value.cap == "obstacle_copies"
    Scene(many[:4], SceneParams(), arm=FOREARM)  # within it
