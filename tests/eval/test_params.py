"""``lago eval --param``: parsing, and bad overrides refused before any process starts."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from lago.eval.run import EvalSpec, check_params, main, parse_param, stack_config


def test_parse_param_reads_yaml_values():
    assert parse_param("refiner.time_mode=fixed_total") == ("refiner", "time_mode", "fixed_total")
    assert parse_param("planner.approach_height=0.1") == ("planner", "approach_height", 0.1)
    assert parse_param("planner.policy_filter_clearance=null") == ("planner", "policy_filter_clearance", None)
    for bad in ("refiner", "refiner.=1", "time_mode=1", "nope.x=1", "refiner.x=[1"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_param(bad)


def test_overrides_reach_the_stack_file():
    spec = EvalSpec(extra_params={"refiner": {"time_mode": "fixed_total"}})
    cfg = stack_config(spec, 7447, log_dir=Path("/tmp"))
    assert cfg["services"]["refiner"]["params"] == {"mode": "minco", "time_mode": "fixed_total"}


@pytest.mark.parametrize(
    "extra,match",
    [
        ({"refiner": {"bogus": 1}}, "no parameter 'bogus'"),
        ({"refiner": {"time_mode": "retimed"}}, "time_mode"),
        ({"planner": {"approach_height": -1.0}}, "approach_height"),
    ],
)
def test_bad_overrides_are_refused(extra, match):
    with pytest.raises(ValueError, match=match):
        check_params(extra)


def test_eval_refuses_a_bad_param_without_starting(capsys):
    assert main(["--param", "refiner.bogus=1", "--episodes", "1"]) == 2
    assert "no parameter 'bogus'" in capsys.readouterr().err


def test_an_image_checkpoint_makes_robot_sim_render_its_cameras(tmp_path):
    import json
    from types import SimpleNamespace

    import numpy as np

    from lago.eval.run import camera_params
    from services.inference.server import InferenceService
    from services.robot_sim.server import RobotSimParams

    ck = tmp_path / "img"
    ck.mkdir()
    (ck / "config.json").write_text(json.dumps({"model": {"cameras": ["ext0", "wrist"], "image_size": [64, 64]}}))
    want = {"images": True, "cameras": ["ext0", "wrist"], "image_size": 64}
    assert camera_params(str(ck)) == want
    sim = stack_config(EvalSpec(checkpoint=str(ck)), 7447, tmp_path)["services"]["robot_sim"]["params"]
    assert {k: sim[k] for k in want} == want
    RobotSimParams(**sim)  # the service takes them
    shipped = Path(__file__).resolve().parents[2] / "checkpoints" / "pick_place_la_cfg"
    if shipped.exists():
        assert camera_params(str(shipped)) == {}  # low-dim
    assert camera_params(str(tmp_path / "nothing")) == {}
    # inference passes the policy's own cameras only (a robot may send more)
    svc = SimpleNamespace(policy=SimpleNamespace(cfg=SimpleNamespace(cameras=("wrist",))))
    frames = {c: np.zeros((2, 8, 8, 3), np.uint8) for c in ("ext0", "ext1", "wrist")}
    req = SimpleNamespace(images=frames)
    assert list(InferenceService._images(svc, req)) == ["wrist"]
    svc.policy.cfg.cameras = ()
    assert InferenceService._images(svc, req) is None
