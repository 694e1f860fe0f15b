"""Config: file loading, environment overrides, clear errors."""

from __future__ import annotations

import pytest

from common.config import env_overrides, load_config


def test_defaults_without_file(tmp_path):
    from common.config import StackConfig

    d = StackConfig()
    assert d.zenoh.multicast_scouting is False and d.zenoh.mode == "client"
    assert d.timing.T_p == 16 and d.timing.T_a == 8


def test_yaml_and_env_overrides(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("robot_id: a1\nzenoh: {connect: ['tcp/127.0.0.1:1']}\nservices: {planner: {params: {mode: local}}}\n")
    env = {
        "LAGO_ZENOH__CONNECT": "tcp/10.0.0.5:7447,tcp/10.0.0.6:7447",
        "LAGO_TIMING__T_A": "6",
        "LAGO_SERVICES__PLANNER__PARAMS__MODE": "goal",
        "LAGO_ZENOH__MULTICAST_SCOUTING": "true",
        "OTHER": "x",
    }
    cfg = load_config(p, env=env)
    assert cfg.robot_id == "a1"
    assert cfg.zenoh.connect == ["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]
    assert cfg.timing.T_a == 6
    assert cfg.zenoh.multicast_scouting is True
    assert cfg.service("planner").params["mode"] == "goal"


def test_toml(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('robot_id = "b2"\n[zenoh]\nmode = "peer"\n')
    assert load_config(p, env={}).zenoh.mode == "peer"


def test_errors_name_the_key(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("zenoh: {mode: satellite}\n")
    with pytest.raises(ValueError, match="mode"):
        load_config(p, env={})
    p.write_text("robot_id: 'a/b'\n")
    with pytest.raises(ValueError, match="robot_id"):
        load_config(p, env={})
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml", env={})
    p.write_text("zenoh: {conect: []}\n")
    with pytest.raises(ValueError, match="conect"):
        load_config(p, env={})


def test_other_lago_variables_are_not_config_keys(tmp_path):
    cfg = load_config(None, env={"LAGO_LOG": "DEBUG", "LAGO_SLOW": "1", "LAGO_ROBOT_ID": "z9"})
    assert cfg.robot_id == "z9"


def test_env_overrides_shape():
    assert env_overrides({"LAGO_ROBOT_ID": "x", "LAGO_ZENOH__MODE": "peer"}) == {
        "robot_id": "x",
        "zenoh": {"mode": "peer"},
    }
