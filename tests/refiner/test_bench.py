"""Refiner benchmark: synthetic demonstrations, dataset windows, JSON output."""

from __future__ import annotations

import json

import numpy as np
import zarr

from lago.bench.refiner import WINDOW, main, make_demo, make_windows, run, windows_from_dataset


def test_synthetic_demos_are_feasible_motions():
    rng = np.random.default_rng(0)
    demo = make_demo(rng)
    assert demo.shape[1] == 10 and demo.shape[0] > 30
    v = np.diff(demo[:, :3], axis=0) / 0.1
    assert np.max(np.abs(v)) < 0.6
    assert set(np.unique(demo[:, 9])) <= {0.0, 1.0} and demo[:, 9].min() == 0.0
    r = demo[:, 3:9]
    np.testing.assert_allclose(np.linalg.norm(r[:, :3], axis=1), 1.0, atol=1e-12)
    w = make_windows(7, seed=3)
    assert w.shape == (7, WINDOW, 10)
    np.testing.assert_array_equal(w, make_windows(7, seed=3))


def test_run_reports_the_three_figures():
    r = run(n=12, seed=1)
    assert 0 < r["p50_ms"] <= r["p95_ms"]
    assert 0.0 <= r["bounds_ok_rate"] <= 1.0
    assert r["bounds_ok_rate"] >= 0.9
    assert r["_n"] == 12


def test_main_json_prints_exactly_one_object(capsys):
    assert main(["--json", "--chunks", "5", "--seed", "2"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    d = json.loads(out[0])
    assert {"p50_ms", "p95_ms", "bounds_ok_rate", "config"} <= set(d)


def test_dataset_windows(tmp_path, capsys):
    rng = np.random.default_rng(4)
    demos = [make_demo(rng) for _ in range(3)]
    actions = np.concatenate(demos).astype(np.float32)
    ends = np.cumsum([len(d) for d in demos]).astype(np.int64)
    path = tmp_path / "ds.zarr"
    root = zarr.open_group(str(path), mode="w")
    root.create_array("data/action", data=actions)
    root.create_array("meta/episode_ends", data=ends)
    w = windows_from_dataset(str(path), 6, seed=0)
    assert w.shape == (6, WINDOW, 10)
    # Every window lies inside one episode: it matches a slice of that episode's actions.
    for win in w:
        hits = [i for i in range(len(actions) - WINDOW + 1) if np.array_equal(actions[i : i + WINDOW], win)]
        assert hits
        start = hits[0]
        last = start + WINDOW - 1
        assert np.searchsorted(ends, start, side="right") == np.searchsorted(ends, last, side="right")
    assert main(["--json", "--chunks", "4", "--dataset", str(path)]) == 0
    d = json.loads(capsys.readouterr().out.strip())
    assert {"p50_ms", "p95_ms", "bounds_ok_rate", "config"} <= set(d)


def test_default_mode_is_the_services_and_all_compares_three(capsys):
    from lago.bench.refiner import SERVICE_TIME_MODE, compare_modes
    from services.refiner.server import RefinerParams

    assert SERVICE_TIME_MODE == RefinerParams().time_mode
    res = compare_modes(make_windows(6, seed=5), seed=5, rounds=2)
    assert set(res) == {"fixed", "fixed_total", "free"}
    assert all(r["_n"] == 6 and r["p50_ms"] > 0 for r in res.values())
    # one step per piece: every refined chunk lasts exactly its 7 pieces
    assert res["fixed"]["_mean_duration_steps"] == 7.0
    assert main(["--json", "--chunks", "4", "--time-mode", "all"]) == 0
    d = json.loads(capsys.readouterr().out.strip())
    assert set(d) == {"fixed", "fixed_total", "free", "config"}


def test_default_is_the_deployed_refiner(capsys, monkeypatch):
    """Time mode, waypoint weight, limits and keypoint count come from the stack file's refiner,
    through the function the service uses; --param selects others."""
    from common.config import load_config
    from lago.bench.refiner import deployed_params
    from services.refiner.server import RefinerParams, RefinerService

    monkeypatch.delenv("LAGO_CONFIG", raising=False)
    cfg = load_config(env={})
    svc = RefinerService(cfg)
    p, params, keypoints = deployed_params(cfg)
    assert p == svc.p and params == svc.refine_params
    assert keypoints == min(p.keypoints, cfg.timing.T_p - cfg.timing.splice_lead) == 15
    assert main(["--json", "--chunks", "3"]) == 0
    d = json.loads(capsys.readouterr().out.strip())
    assert d["config"]["refiner"] == RefinerParams(**cfg.service("refiner").params).model_dump()
    assert d["config"]["keypoints"] == 15
    assert d["config"]["refine"]["time_mode"] == p.time_mode
    assert d["config"]["refine"]["pos_lo"] == list(cfg.limits.workspace_lo)
    assert main(["--json", "--chunks", "3", "--param", "refiner.keypoints=8", "--param", "refiner.time_mode=free"]) == 0
    d = json.loads(capsys.readouterr().out.strip())
    assert d["config"]["keypoints"] == 8 and d["config"]["refine"]["time_mode"] == "free"
    assert main(["--json", "--chunks", "3", "--param", "refiner.mode=bypass"]) == 2
    assert "bypass" in capsys.readouterr().err
