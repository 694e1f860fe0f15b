"""The study grids, their checkpoint resolution, caching and reports (no rollouts: the e2e tests run the stack)."""

from __future__ import annotations

import json

import pytest

from common.episode_log import EpisodeLog
from lago.eval.experiments import cli, paper
from lago.eval.experiments import studies as S


@pytest.fixture
def settings(tmp_path):
    ck = tmp_path / "checkpoints"
    (ck / "pick_place_la_cfg").mkdir(parents=True)
    for f in ("config.json", "normalizer.json", "model.safetensors"):
        (ck / "pick_place_la_cfg" / f).write_text("{}")
    return S.StudySettings(episodes=7, checkpoints=ck)


def test_grids_cover_the_papers_studies(settings):
    q1 = S.q1_points(settings)
    assert {(p.keys["variant"], p.keys["shift"]) for p in q1} == {
        (v, s) for v in ("sail", "cfg", "la_cfg") for s in range(5)
    }
    assert all(p.spec.delay == 0 and p.spec.planner == "none" and p.spec.shift == p.keys["shift"] for p in q1)
    q2 = S.q2_points(settings)
    assert len(q2) == 12 and {p.keys["method"] for p in q2} == {"dp", "lago", "lago_no_refiner"}
    assert all((p.spec.refiner == "off") == (p.keys["method"] == "lago_no_refiner") for p in q2)
    q3 = S.q3_points(settings)
    assert len(q3) == 12 and all(p.spec.obstacles for p in q3)
    assert {p.spec.planner for p in q3} == {"none", "local", "goal"}
    long = S.long_points(settings)
    assert [p.spec.planner for p in long] == ["none", "goal", "goal"] and "keyboard" in long[0].spec.checkpoint
    assert [p.spec.extra_params for p in long] == [{}, {}, {"planner": {"finish_plan": True}}]
    # the hand-back variant is its own command (and cache entry), which reproduces it
    assert S.eval_command(long[2].spec) == S.eval_command(long[1].spec) + " --param planner.finish_plan=true"
    assert all(p.spec.episodes == 7 for p in q1 + q2 + q3 + long)


def test_checkpoint_resolution(settings):
    # the shipped checkpoint when the study has none of its own; the study's own when it exists
    assert S.checkpoint_path(settings, "pick_place", "la_cfg") == settings.checkpoints / "pick_place_la_cfg"
    assert S.checkpoint_path(settings, "pick_place", "dp") == settings.checkpoints / "studies" / "pick_place_dp"
    own = settings.checkpoints / "studies" / "pick_place_la_cfg"
    own.mkdir(parents=True)
    (own / "config.json").write_text("{}")
    assert S.checkpoint_path(settings, "pick_place", "la_cfg") == own
    assert S.checkpoint_path(settings, "pick_place", "la_cfg", "keyboard").name == "pick_place_keyboard_la_cfg"
    # a named override wins over both, and only for its name
    settings.overrides = {"pick_place_la_cfg": str(settings.checkpoints / "pick_place_la_cfg_dart")}
    assert S.checkpoint_path(settings, "pick_place", "la_cfg").name == "pick_place_la_cfg_dart"
    assert S.checkpoint_path(settings, "pick_place", "dp") == settings.checkpoints / "studies" / "pick_place_dp"


def test_cli_checkpoint_override_is_checked(tmp_path, capsys):
    for bad in ("pick_place_la_cfg", f"pick_place_la_cfg={tmp_path / 'nothing'}"):
        with pytest.raises(SystemExit):
            cli.main(["q3", "--report-only", "--checkpoint", bad])
    err = capsys.readouterr().err
    assert "NAME=PATH" in err and "no checkpoint" in err


def test_eval_command_reproduces_the_point(settings):
    pt = S.q3_points(settings)[2]
    cmd = S.eval_command(pt.spec)
    assert cmd.startswith("lago eval --task pick_place ") and "--planner goal" in cmd and cmd.endswith("--obstacles")
    assert "--episodes 7" in cmd and "--delay 3" in cmd


def test_missing_checkpoints_are_reported_not_run_and_cache_is_used(settings, tmp_path):
    pts = S.q3_points(
        S.StudySettings(episodes=7, checkpoints=settings.checkpoints, tasks=("pick_place", "cup_transfer"))
    )
    # a cached result for one point whose checkpoint exists
    cached = pts[0]
    d = tmp_path / "runs" / "q3" / cached.name
    d.mkdir(parents=True)
    agg = {
        "episodes": 7,
        "sr": 0.5,
        "atr_s": 12.0,
        "con": 0.1,
        "con_pos_m": 0.01,
        "isj": 5.0,
        "collisions": 3.0,
        "starvation": 0.0,
        "stale": 0.0,
    }
    ck_id = S.checkpoint_id(cached.spec.checkpoint)
    (d / "summary.json").write_text(
        json.dumps({"aggregate": agg, "command": S.eval_command(cached.spec), "checkpoint_id": ck_id})
    )
    S.run_points(pts, runs_dir=tmp_path / "runs", progress=lambda m: None, cached_only=True)
    assert cached.result["sr"] == 0.5
    # new weights under the same path: the cached result is not reused
    (settings.checkpoints / "pick_place_la_cfg" / "model.safetensors").write_text("{ }")
    again = S.q3_points(settings)
    S.run_points(again, runs_dir=tmp_path / "runs", progress=lambda m: None, cached_only=True)
    assert again[0].result is None
    (settings.checkpoints / "pick_place_la_cfg" / "model.safetensors").write_text("{}")
    cup = [p for p in pts if p.keys["task"] == "cup_transfer"]
    assert all(p.result is None and p.note.startswith("not run: no checkpoint") for p in cup)
    # a stale cache (another command) is not reused
    (d / "summary.json").write_text(
        json.dumps({"aggregate": agg, "command": "lago eval --other", "checkpoint_id": ck_id})
    )
    fresh = S.q3_points(settings)
    S.run_points(fresh, runs_dir=tmp_path / "runs", progress=lambda m: None, cached_only=True)
    assert fresh[0].result is None


def test_reports_put_the_papers_numbers_beside_ours(settings, tmp_path):
    pts = S.q2_points(settings)
    for p in pts:
        if p.keys["task"] == "pick_place":
            p.result = {
                "episodes": 7,
                "sr": 0.25,
                "atr_s": 10.0,
                "con": 0.5,
                "con_pos_m": 0.05,
                "isj": 2e5,
                "isj_action": 30.0,
                "collisions": 0.0,
                "starvation": 0.0,
                "stale": 0.0,
                "outcomes": {"success": 2, "failure": 1, "timeout": 4, "aborted": 0},
            }
    path = S.write_report("q2", pts, "lago study q2 --episodes 7", out_dir=tmp_path)
    text = path.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| pick_place | dp |"))
    assert "0.250" in row and "2.00e+05" in row and str(paper.TABLE_I["pick_place"]["dp"][0]) in row
    assert "| 0.050 |" in row and "| ok 2, fail 1, time 4 |" in row
    assert (tmp_path / "q2.png").stat().st_size > 1000
    assert "| box_organizing | lago_no_refiner |" in text and "0.041" in text
    assert json.loads((tmp_path / "q2.json").read_text())[0]["command"].startswith("lago eval")


def test_q3_report_gives_intervals_and_the_bodies_that_touched(settings, tmp_path):
    pts = S.q3_points(settings)
    base = {"episodes": 50, "atr_s": 10.0, "con": 0.3, "con_pos_m": 0.01, "isj": 2e4, "starvation": 0.0}
    pts[0].result = dict(base, sr=0.86, collisions=5.0, collisions_by_body={"hand": 3.0, "finger_r_body": 2.0})
    # a result cached before the interval was stored: computed from sr and episodes
    pts[1].result = dict(base, sr=0.0, collisions=0.0, collisions_by_body={})
    text = S.write_report("q3", pts, "lago study q3", out_dir=tmp_path).read_text()
    row0 = next(line for line in text.splitlines() if line.startswith("| pick_place | none |"))
    row1 = next(line for line in text.splitlines() if line.startswith("| pick_place | local |"))
    assert "0.860 (0.738–0.930)" in row0 and "hand 3, finger_r 2" in row0
    assert "0.000 (0.000–0.071)" in row1 and "| – |" in row1


def test_cli_rejects_unknown_task():
    with pytest.raises(SystemExit):
        cli.main(["q3", "--tasks", "juggling", "--report-only"])


def test_long_range_report_measures_the_paths(settings, tmp_path):
    import numpy as np

    pts = S.long_points(settings)
    t = np.linspace(0.0, 1.0, 200)[:, None]
    z = 0.0 * t
    shapes = {
        "none": np.concatenate([np.c_[0.3 * t, z, z], np.c_[0.3 + z, 0.2 * t, z]]),  # keyboard staircase
        "goal": np.c_[0.3 * t, 0.2 * t, z],
    }  # direct
    for p in pts:
        p.run_dir = tmp_path / "runs" / p.name
        ep = p.run_dir / "episodes"
        ep.mkdir(parents=True)
        for i, outcome in enumerate(("success", "timeout")):
            path = shapes[p.spec.planner] + i
            EpisodeLog(
                cmd=np.zeros((len(path), 10)),
                committed=np.zeros((0, 4, 10)),
                new=np.zeros((0, 4, 10)),
                delta=np.zeros(0, int),
                accepted=np.zeros(0, bool),
                ee_pos=path,
            ).save(ep / f"episode_{i:04d}.npz")
            (ep / f"episode_{i:04d}.json").write_text(json.dumps({"outcome": outcome}))
        p.result = {"episodes": 2, "sr": 0.5, "atr_s": 20.0, "isj": 1e4}
    assert S.path_figures(pts[0]) == {"n": 1, "length_m": pytest.approx(0.5, abs=0.01), "aligned_frac": 1.0}
    assert S.path_figures(pts[1])["aligned_frac"] == 0.0
    text = S.write_report("long", pts, "lago study long", out_dir=tmp_path / "rep").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| none |"))
    assert row.endswith("| 1.000 |") and "long_paths.png" in text
    assert sum(line.startswith("| goal |") for line in text.splitlines()) == 2  # both hand-back rules
    assert (tmp_path / "rep" / "long_paths.png").stat().st_size > 1000


def test_reports_name_the_command_that_reproduces_them():
    assert cli.reproducing_command(["q2", "--episodes", "20", "--report-only"]) == "lago study q2 --episodes 20"
    assert cli.reproducing_command(["q1", "--rerun", "--tasks", "a b"]) == "lago study q1 --tasks 'a b'"
