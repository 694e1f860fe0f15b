import json

import numpy as np

from lago.bench.planner import main, make_scenes, run
from services.planner.collision import Scene


def test_scenes_are_deterministic_and_blocked():
    a = make_scenes(5, 3)
    b = make_scenes(5, 3)
    for pa, pb in zip(a, b):
        assert np.array_equal(pa["start"], pb["start"]) and pa["obstacles"] == pb["obstacles"]
        assert 1 <= len(pa["obstacles"]) <= 3
    blocked = sum(Scene(p["obstacles"]).segment_collides(p["start"], p["goal"]) for p in make_scenes(20, 0))
    assert blocked >= 10  # obstacles are placed across the start-goal line


def test_run_keys():
    r = run(n_scenes=4, seed=1)
    for k in ("p50_ms", "p95_ms", "success_rate", "los_p50_us"):
        assert np.isfinite(r[k]) and r[k] >= 0
    assert 0.0 <= r["success_rate"] <= 1.0


def test_main_json_measures_the_deployed_planner(capsys, monkeypatch):
    from common.config import load_config
    from services.planner.server import PlannerParams

    monkeypatch.delenv("LAGO_CONFIG", raising=False)
    deployed = PlannerParams(**load_config(env={}).service("planner").params)
    assert main(["--json", "--scenes", "2", "--seed", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"p50_ms", "p95_ms", "success_rate", "los_p50_us", "r_ee", "config"} <= set(out)
    # the stack file's planner, not the library default SceneParams.r_ee = 0.05
    assert out["r_ee"] == deployed.r_ee == out["config"]["scene"]["r_ee"] == 0.09
    assert out["config"]["planner"] == deployed.model_dump()
    assert out["config"]["scene"]["lo"] == list(load_config(env={}).limits.workspace_lo)
    assert main(["--json", "--scenes", "2", "--param", "planner.r_ee=0.05"]) == 0
    assert json.loads(capsys.readouterr().out)["config"]["scene"]["r_ee"] == 0.05


def test_main_refuses_a_bad_param(capsys):
    assert main(["--json", "--scenes", "1", "--param", "planner.r_eee=0.05"]) == 2
    assert "no parameter 'r_eee'" in capsys.readouterr().err


def test_scene_set_classes_are_deterministic_and_per_class():
    from lago.bench.planner import CLASSES, make_scene_set

    a = make_scene_set(3, 2)
    b = make_scene_set(3, 2)
    assert [p["cls"] for p in a] == [c for c in CLASSES for _ in range(3)]
    for pa, pb in zip(a, b):
        assert np.array_equal(pa["start"], pb["start"]) and np.array_equal(pa["start_v"], pb["start_v"])
        assert pa["obstacles"] == pb["obstacles"] and pa["feasible"] == pb["feasible"]
    # a class's scenes do not depend on which other classes are generated
    only = make_scene_set(3, 2, classes=("moving",))
    assert all(np.array_equal(x["goal"], y["goal"]) for x, y in zip(only, [p for p in a if p["cls"] == "moving"]))
    for p in a:
        if p["cls"] == "moving":
            assert np.any(p["start_v"] != 0) and np.all(np.abs(p["start_v"]) <= 0.4)
            assert np.all(np.abs(p["start_a"]) <= 1.0)
        if p["cls"] in ("rest", "moving"):
            assert p["feasible"]


def test_feasibility_refuses_a_closed_wall_and_a_start_that_cannot_brake():
    from lago.bench.planner import feasibility
    from services.planner.collision import SceneParams

    sp = SceneParams()
    wall = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [1.0, 0.02, 1.0]}]
    s, g = np.array([0.5, -0.25, 0.3]), np.array([0.5, 0.25, 0.3])
    assert feasibility(Scene(wall, sp), s, g)["why"] == "no_path"
    assert feasibility(Scene([], sp), s, g)["feasible"]
    ball = [{"kind": "sphere", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [0.05]}]
    start = np.array([0.5, -(0.05 + sp.clearance + 0.01), 0.3])
    assert (
        feasibility(Scene(ball, sp), start, np.array([0.5, -0.3, 0.3]), np.array([0.0, 0.4, 0.0]))["why"]
        == "cannot_brake"
    )


def test_run_reports_every_class():
    from lago.bench.planner import CLASSES

    r = run(n_scenes=2, seed=3)
    assert set(r["classes"]) == set(CLASSES)
    for c in r["classes"].values():
        assert {"success_rate", "p50_ms", "p95_ms", "feasible", "refused", "unsafe"} <= set(c)
        assert c["unsafe"] == 0
    assert "rest_success_rate" in r["classes"]["moving"]
