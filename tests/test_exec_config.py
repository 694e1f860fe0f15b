"""ExecutorConfig: its defaults are the stack config's, its checks name the field."""

from __future__ import annotations

import pytest

from common.config import LimitsConfig, TimingConfig, WatchdogConfig
from common.exec_config import ExecutorConfig


def test_defaults_are_the_stack_config_defaults():
    cfg, timing, limits, wd = ExecutorConfig(), TimingConfig(), LimitsConfig(), WatchdogConfig()
    for name in ("dt", "control_hz", "T_p", "T_o", "T_a", "T_f"):
        assert getattr(cfg, name) == getattr(timing, name), name
    for name in ("workspace_lo", "workspace_hi", "v_max", "a_max", "following_error_m", "following_error_s"):
        assert getattr(cfg, name) == getattr(limits, name), name
    assert (cfg.driver_budget_ms, cfg.watchdog_policy, cfg.watchdog_abort_after) == (
        wd.budget_ms,
        wd.policy,
        wd.abort_after,
    )
    assert cfg == ExecutorConfig.from_stack(timing, limits, wd)
    assert isinstance(cfg.workspace_lo, tuple) and isinstance(cfg.workspace_hi, tuple)


def test_default_values_are_the_project_conventions():
    cfg = ExecutorConfig()
    assert (cfg.dt, cfg.control_hz, cfg.T_p, cfg.T_o, cfg.T_a, cfg.T_f) == (0.1, 100.0, 16, 2, 8, 4)
    assert cfg.workspace_lo == (0.25, -0.45, 0.02) and cfg.workspace_hi == (0.80, 0.45, 0.60)
    assert (cfg.v_max, cfg.a_max) == (0.6, 3.0)
    assert cfg.usable == 15 and cfg.ticks_per_step == 10


def test_from_stack_takes_overrides():
    cfg = ExecutorConfig.from_stack(TimingConfig(T_a=6), LimitsConfig(v_max=0.3), mode="stepped", stepped_delay=2)
    assert (cfg.T_a, cfg.v_max, cfg.mode, cfg.stepped_delay) == (6, 0.3, "stepped", 2)


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"T_p": 1}, "T_p"),
        ({"T_a": 17}, "T_a"),
        ({"T_f": 0}, "T_f"),
        ({"workspace_lo": (0.0, 0.0)}, "workspace_lo"),
        ({"workspace_hi": (0.25, 0.45, 0.60)}, "workspace_hi"),
        ({"v_max": 0.0}, "v_max"),
        ({"usable_len": 16}, "usable_len"),
        ({"td_initial": 8}, "td_initial"),
        ({"mode": "fast"}, "mode"),
        ({"stepped_delay": 16}, "stepped_delay"),
        ({"forced_shift": 13}, "forced_shift"),
        ({"watchdog_policy": "ignore"}, "watchdog_policy"),
        ({"control_hz": 95.0}, "control_hz"),
        ({"max_tilt": 0.0}, "max_tilt"),
        ({"max_tilt": 4.0}, "max_tilt"),
        ({"max_tilt": float("nan")}, "max_tilt"),
    ],
)
def test_a_bad_value_is_refused_by_name(kw, field):
    with pytest.raises(ValueError, match=field):
        ExecutorConfig(**kw)


def test_a_slow_arm_needs_no_face_deceleration_change():
    """a_max below the default a_face is valid: the face braking then plans with a_max."""
    import numpy as np

    from common.exec_command import limit

    cfg = ExecutorConfig.from_stack(TimingConfig(), LimitsConfig(a_max=0.3), mode="stepped")
    assert cfg.a_max == 0.3 and cfg.a_face == LimitsConfig().a_face
    lo, hi = np.zeros(3), np.ones(3)
    p0, v0 = np.array([0.5, 0.5, 0.98]), np.array([0.0, 0.0, 0.105])
    far = np.array([0.5, 0.5, 2.0])
    _, v, _ = limit(p0, v0, far, far, 0.01, lo, hi, 0.6, cfg.a_max, cfg.a_face)
    assert np.all(np.abs(v - v0) <= cfg.a_max * 0.01 + 1e-12)
    assert v[2] * 0.01 + v[2] ** 2 / (2 * cfg.a_max) <= 0.02 + 1e-9  # can still stop at the face
