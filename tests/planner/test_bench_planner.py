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
