import numpy as np
import pytest

from services.planner.astar import AStarParams, astar, astar_world, nearest_free_index, octile3d
from services.planner.collision import OccupancyGrid, Scene

WALL = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.02, 0.15, 0.15]}]


def _grid(occ):
    return OccupancyGrid(origin=np.zeros(3), resolution=1.0, occupied=occ, inflation=0.0)


def _check_path(grid, res, start, goal):
    assert res.reason == "ok" and res.path is not None
    c = res.cells
    assert np.array_equal(c[0], start) and np.array_equal(c[-1], goal)
    step = np.abs(np.diff(c, axis=0))
    assert step.max() <= 1 and (step.sum(axis=1) >= 1).all()  # 26-connected moves
    assert grid.is_free_index(c).all()


def test_octile():
    assert octile3d(np.array([0, 0, 5])) == pytest.approx(5)
    assert octile3d(np.array([3, 3, 3])) == pytest.approx(3 * np.sqrt(3))
    assert octile3d(np.array([-2, 1, 0])) == pytest.approx(np.sqrt(2) + 1)


def test_open_grid_optimal():
    g = _grid(np.zeros((10, 10, 10), bool))
    r = astar(g, [0, 0, 0], [9, 5, 2], AStarParams(heuristic_weight=1.0))
    _check_path(g, r, [0, 0, 0], [9, 5, 2])
    length = np.linalg.norm(np.diff(r.cells, axis=0), axis=1).sum()
    assert length == pytest.approx(octile3d(np.array([9, 5, 2])))


def test_path_around_wall():
    sc = Scene(WALL)
    a, b = np.array([0.35, 0.0, 0.3]), np.array([0.65, 0.0, 0.3])
    assert sc.segment_collides(a, b)
    r = astar_world(sc.grid, a, b)
    _check_path(sc.grid, r, sc.grid.world_to_index(a), sc.grid.world_to_index(b))
    # Every cell centre on the path keeps the inflated clearance.
    assert sc.signed_distance(r.path).min() >= sc.params.clearance


def test_boxed_in_no_path():
    occ = np.zeros((9, 9, 9), bool)
    occ[2:7, 2:7, 2:7] = True
    occ[3:6, 3:6, 3:6] = False  # hollow shell around the start
    g = _grid(occ)
    r = astar(g, [4, 4, 4], [0, 0, 0])
    assert r.path is None and r.reason == "no_path" and not r.ok
    assert r.expansions == 0  # different free components: answered without search


def test_blocked_endpoints():
    occ = np.zeros((5, 5, 5), bool)
    occ[2, 2, 2] = True
    g = _grid(occ)
    assert astar(g, [2, 2, 2], [0, 0, 0]).reason == "start_blocked"
    assert astar(g, [0, 0, 0], [2, 2, 2]).reason == "goal_blocked"
    assert astar(g, [0, 0, 0], [7, 0, 0]).reason == "goal_blocked"  # outside the grid
    assert np.array_equal(nearest_free_index(g, [2, 2, 2], 1), [1, 2, 2])
    r = astar_world(g, [2, 2, 2], [4, 4, 4], snap_radius=1)
    assert r.ok and g.is_free_index(r.cells).all()


def test_budget_deterministic():
    g = _grid(np.zeros((30, 30, 30), bool))
    p = AStarParams(max_expansions=10, heuristic_weight=1.0)
    r1 = astar(g, [0, 0, 0], [29, 29, 29], p)
    r2 = astar(g, [0, 0, 0], [29, 29, 29], p)
    assert r1.reason == "budget" and r1.path is None and r1.expansions == r2.expansions == 11
    calls = []

    def budget():
        calls.append(1)
        return True

    r3 = astar(g, [0, 0, 0], [29, 0, 0], AStarParams(check_every=1, heuristic_weight=1.0), budget)
    assert r3.reason == "budget" and len(calls) == 1


def test_same_cell():
    g = _grid(np.zeros((3, 3, 3), bool))
    r = astar(g, [1, 1, 1], [1, 1, 1])
    assert r.ok and r.path.shape == (1, 3)


def test_bad_params():
    with pytest.raises(ValueError, match="max_expansions"):
        AStarParams(max_expansions=0)
    with pytest.raises(ValueError, match="start and goal"):
        astar(_grid(np.zeros((3, 3, 3), bool)), [0, 0], [1, 1, 1])
