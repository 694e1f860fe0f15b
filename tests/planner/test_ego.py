import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lago.bench.planner import make_scenes, verify_plan
from services.planner.collision import Scene
from services.planner.ego import (
    EgoParams,
    Limits,
    Pairs,
    _FusedCost,
    bounds_cost,
    collision_cost,
    feasibility_cost,
    phi,
    plan,
    smoothness_cost,
)
from tests.planner import SPHERE_5CM

BOX = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.05, 0.08, 0.08]}]


def _fd_grad(f, Q, h=1e-7):
    g = np.zeros_like(Q)
    for idx in np.ndindex(Q.shape):
        Qp, Qm = Q.copy(), Q.copy()
        Qp[idx] += h
        Qm[idx] -= h
        g[idx] = (f(Qp)[0] - f(Qm)[0]) / (2 * h)
    return g


def _random_pairs(rng, N, P=12):
    v = rng.normal(size=(P, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return Pairs(rng.integers(3, N - 3, size=P), rng.normal(size=(P, 3)) * 0.05, v)


@pytest.fixture
def Q():
    rng = np.random.default_rng(0)
    return np.cumsum(rng.normal(scale=0.05, size=(14, 3)), axis=0) + 0.4


def test_phi_is_c2():
    s_f = 0.08
    h = 1e-6
    for c0 in (0.0, s_f):
        v, d = phi(np.array([c0 - h, c0 + h]), s_f)
        assert abs(v[1] - v[0]) < 1e-6 and abs(d[1] - d[0]) < 1e-5
        # second derivative from one-sided differences of dphi on each side of the joint
        _, dl = phi(np.array([c0 - 2 * h, c0 - h]), s_f)
        _, dr = phi(np.array([c0 + h, c0 + 2 * h]), s_f)
        assert abs((dr[1] - dr[0]) / h - (dl[1] - dl[0]) / h) < 1e-3
    c = np.linspace(-0.05, 0.3, 401)
    v, d = phi(c, s_f)
    assert (v[c <= 0] == 0).all() and (np.diff(v) >= -1e-15).all()
    assert np.allclose(d[1:-1], np.gradient(v, c)[1:-1], atol=5e-3)
    assert np.allclose(v[c > s_f], 3 * s_f * c[c > s_f] ** 2 - 3 * s_f**2 * c[c > s_f] + s_f**3)


def test_smoothness_gradient(Q):
    assert np.allclose(smoothness_cost(Q)[1], _fd_grad(smoothness_cost, Q), atol=1e-6)


def test_feasibility_gradient(Q):
    f = lambda X: feasibility_cost(X, 0.05, 0.6, 3.0)  # noqa: E731
    val, g = f(Q)
    assert val > 0  # some limits are violated at this spacing, so the test can fail
    assert np.allclose(g, _fd_grad(f, Q), rtol=1e-5, atol=1e-4)


def test_collision_gradient(Q):
    rng = np.random.default_rng(1)
    pairs = _random_pairs(rng, Q.shape[0])
    f = lambda X: collision_cost(X, pairs, 0.08)  # noqa: E731
    val, g = f(Q)
    assert val > 0
    assert np.allclose(g, _fd_grad(f, Q), rtol=1e-5, atol=1e-8)


def test_bounds_gradient(Q):
    lo, hi = np.array([0.45, 0.4, 0.35]), np.array([0.6, 0.6, 0.6])
    f = lambda X: bounds_cost(X, lo, hi)  # noqa: E731
    assert f(Q)[0] > 0
    assert np.allclose(f(Q)[1], _fd_grad(f, Q), atol=1e-6)


def test_fused_cost_matches_terms_and_gradient(Q):
    rng = np.random.default_rng(2)
    pairs = _random_pairs(rng, Q.shape[0])
    lo, hi = np.array([0.3, 0.3, 0.3]), np.array([0.6, 0.6, 0.6])
    lam = (1.0, 300.0, 0.5, 10.0)
    dt, s_f = 0.05, 0.08
    N = Q.shape[0]
    cost = _FusedCost(Q, 3, N - 4, dt, pairs, s_f, lam, 0.6, 3.0, lo, hi)
    y = cost.to_y(Q[3 : N - 3])
    assert np.allclose(cost.to_x(y), Q[3 : N - 3].ravel())
    f, g = cost(y)
    ref = (
        lam[0] * smoothness_cost(Q)[0]
        + lam[1] * collision_cost(Q, pairs, s_f)[0]
        + lam[2] * feasibility_cost(Q, dt, 0.6, 3.0)[0]
        + lam[3] * bounds_cost(Q[3 : N - 3], lo, hi)[0]  # the box applies to the free points
    )
    assert f == pytest.approx(ref, rel=1e-10)
    h = 1e-6
    fd = np.array([(cost(y + h * e)[0] - cost(y - h * e)[0]) / (2 * h) for e in np.eye(y.size)])
    assert np.allclose(g, fd, rtol=1e-4, atol=1e-5 * np.abs(fd).max())


def test_plan_around_box():
    sc = Scene(BOX)
    start, goal = np.array([0.3, 0.0, 0.3]), np.array([0.7, 0.0, 0.3])
    r = plan(start, goal, sc)
    assert r.success and r.reason == "ok"
    ver = verify_plan(r, sc, start, goal, Limits())
    assert ver["ok"], ver
    assert np.allclose(r.positions[0], start) and np.allclose(r.positions[-1], goal, atol=1e-9)
    assert np.allclose(np.diff(r.times), 0.1)
    assert r.n_pairs > 0


def test_free_line_plan_is_straightish():
    sc = Scene([])
    start, goal = np.array([0.3, -0.2, 0.2]), np.array([0.7, 0.2, 0.4])
    r = plan(start, goal, sc)
    assert r.success and r.n_pairs == 0
    u = (goal - start) / np.linalg.norm(goal - start)
    off = (r.positions - start) - ((r.positions - start) @ u)[:, None] * u
    assert np.abs(off).max() < 1e-3


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    v0=st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3),
)
def test_random_scene_plans_are_safe_and_feasible(seed, v0):
    prob = make_scenes(1, seed)[0]
    sc = Scene(prob["obstacles"])
    lim = Limits()
    r = plan(prob["start"], prob["goal"], sc, start_v=np.array(v0), limits=lim)
    if not r.success:
        # Failures must be explicit; they are rare (measured by the benchmark).
        assert r.reason in {"collision", "limits", "workspace", "no_path", "astar_budget"}
        return
    sp = r.spline
    t = np.linspace(0, sp.duration, 3000)
    x = sp.evaluate(t)
    # the planner checks its curve every check_step (4 mm); between two checks a curve passing
    # an obstacle tangentially can dip a few micrometres deeper (found: 4 µm), far inside s_m
    assert sc.signed_distance(x).min() >= sc.params.clearance - 1e-4
    assert np.abs(sp.evaluate(t, 1)).max() <= lim.v_max * (1 + 1e-3)
    assert np.abs(sp.evaluate(t, 2)).max() <= lim.a_max * (1 + 1e-3)
    assert np.allclose(x[0], prob["start"]) and np.allclose(sp.evaluate(0.0, 1), v0)
    assert np.linalg.norm(x[-1] - prob["goal"]) < 0.01
    assert sc.in_workspace(x, 1e-6).all()


def test_random_scene_success_rate():
    ok = []
    for p in make_scenes(20, 123):
        sc = Scene(p["obstacles"])
        ok.append(verify_plan(plan(p["start"], p["goal"], sc), sc, p["start"], p["goal"], Limits())["ok"])
    assert np.mean(ok) >= 0.9


def test_goal_inside_obstacle_fails_clearly():
    sc = Scene(BOX)
    r = plan([0.3, 0.0, 0.3], [0.5, 0.0, 0.3], sc)
    assert not r.success and r.reason == "goal_blocked"
    assert r.positions.shape == (0, 3)


def test_goal_beside_an_obstacle_is_pushed_out_to_the_clearance():
    # a grasp 6 cm above the box top: inside the 8 cm clearance, outside the box
    sc = Scene(BOX, SPHERE_5CM)
    goal = np.array([0.5, 0.0, 0.3 + 0.08 + 0.06])
    r = plan([0.3, 0.0, 0.3], goal, sc)
    assert r.success, r.reason
    pushed = r.info["goal_pushed_m"]
    assert 0.0 < pushed <= EgoParams().goal_push_max
    np.testing.assert_allclose(r.positions[-1], r.goal, atol=1e-6)
    assert np.linalg.norm(r.goal - goal) == pytest.approx(pushed)
    assert sc.signed_distance(r.goal) >= sc.params.clearance
    assert np.all(sc.signed_distance(r.positions) >= sc.params.r_ee)
    # deeper than the push limit: still a clear failure
    assert (
        plan([0.3, 0.0, 0.3], [0.5, 0.0, 0.3 + 0.08 + 0.005], sc, params=EgoParams(goal_push_max=0.02)).reason
        == "goal_blocked"
    )


def test_start_in_collision_fails_clearly():
    sc = Scene(BOX)
    r = plan([0.5, 0.0, 0.3], [0.7, 0.2, 0.3], sc)
    assert not r.success and r.reason == "start_in_collision"


def test_enclosed_goal_fails():
    # Goal free but enclosed by a shell of obstacles: no feasible motion exists.
    walls = []
    c = np.array([0.55, 0.0, 0.3])
    for ax in range(3):
        for sgn in (-1, 1):
            pos = c.copy()
            pos[ax] += sgn * 0.14
            size = [0.16, 0.16, 0.16]
            size[ax] = 0.01
            walls.append({"kind": "box", "pos": pos.tolist(), "quat": [1, 0, 0, 0], "size": size})
    sc = Scene(walls)
    r = plan([0.3, -0.3, 0.3], c, sc)
    assert not r.success and r.reason in {"no_path", "astar_budget"}


def test_deterministic():
    prob = make_scenes(1, 7)[0]
    r1 = plan(prob["start"], prob["goal"], Scene(prob["obstacles"]))
    r2 = plan(prob["start"], prob["goal"], Scene(prob["obstacles"]))
    assert r1.success == r2.success and r1.reason == r2.reason
    assert np.array_equal(r1.positions, r2.positions)


def test_goal_outside_workspace_is_clipped():
    r = plan([0.4, 0.0, 0.3], [0.9, 0.0, 0.3], Scene([]))
    assert r.success and r.goal_clipped and np.allclose(r.positions[-1], [0.8, 0.0, 0.3])


@pytest.mark.parametrize(
    "obstacles,start,start_v",
    [([], [0.4, 0.0, 0.3], [-0.5, 0.4, 0.0]), (BOX, [0.3, 0.0, 0.3], [0.2, -0.3, 0.1])],
)
def test_moving_start_respects_limits(obstacles, start, start_v):
    lim = Limits(v_max=0.6, a_max=3.0)
    sc = Scene(obstacles)
    r = plan(start, [0.7, 0.0, 0.3], sc, start_v=start_v, start_a=[0.5, 0.0, -0.5], limits=lim)
    assert r.success, r.reason
    t = np.linspace(0, r.duration, 2000)
    assert np.allclose(r.spline.evaluate(0.0, 1), start_v)
    assert np.abs(r.spline.evaluate(t, 1)).max() <= 0.6 * 1.001
    assert np.abs(r.spline.evaluate(t, 2)).max() <= 3.0 * 1.001
    assert sc.signed_distance(r.spline.evaluate(t)).min() >= sc.params.clearance - 1e-9


def test_bad_input():
    sc = Scene([])
    with pytest.raises(ValueError, match="goal"):
        plan([0.4, 0, 0.3], [np.nan, 0, 0], sc)
    with pytest.raises(ValueError, match="start_v"):
        plan([0.4, 0, 0.3], [0.5, 0, 0.3], sc, start_v=[1, 2])
    with pytest.raises(ValueError, match="v_max"):
        Limits(v_max=0)
    with pytest.raises(ValueError, match="build_grid"):
        plan([0.4, 0, 0.3], [0.5, 0, 0.3], Scene([], build_grid=False))


def test_start_within_margin_moves_away():
    # 0.06 m from the box: inside r_ee + s_m but not touching; the plan must not get closer.
    sc = Scene(BOX)
    start = np.array([0.39, 0.0, 0.3])
    r = plan(start, [0.3, 0.2, 0.3], sc)
    assert r.success, r.reason
    d = sc.signed_distance(r.spline.evaluate(np.linspace(0, r.duration, 1000)))
    assert d.min() >= sc.signed_distance(start) - 2e-3 and d[-1] >= sc.params.clearance


def test_start_state_far_beyond_the_limits_fails_fast_without_blowing_up():
    # A jump in the committed plan once produced v0 ~ hundreds of m/s; re-timing then stretched
    # the spline to ~1e9 s and the collision check tried to allocate hundreds of GiB.
    import time as _time

    from services.planner.collision import Scene
    from services.planner.ego import MAX_PLAN_DURATION_S, plan

    scene = Scene([{"kind": "box", "pos": [0.5, 0.0, 0.15], "quat": [1, 0, 0, 0], "size": [0.03, 0.1, 0.15]}])
    t0 = _time.perf_counter()
    res = plan(
        np.array([0.35, 0.0, 0.15]),
        np.array([0.7, 0.0, 0.15]),
        scene,
        start_v=np.array([300.0, -80.0, 50.0]),
        start_a=np.array([5e4, 0.0, 0.0]),
    )
    assert _time.perf_counter() - t0 < 10.0
    assert res.spline is None or res.spline.duration <= MAX_PLAN_DURATION_S * 4
    assert not res.success or (res.max_vel_ratio <= 1.01 and res.max_acc_ratio <= 1.01)
