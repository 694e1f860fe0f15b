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
