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


def test_main_json(capsys):
    assert main(["--json", "--scenes", "2", "--seed", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"p50_ms", "p95_ms", "success_rate", "los_p50_us"}
