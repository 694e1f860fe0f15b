"""The episode log: what the executor records, written and read back through one typed class."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.episode_log import SCHEMA_VERSION, EpisodeLog, as_episode_log
from common.execution import Executor, ExecutorConfig
from tests.test_execution import START, TrackerRobot, drive_stepped, line_chunk


def _episode(ticks: int = 400) -> tuple[Executor, ExecutorConfig]:
    cfg = ExecutorConfig(mode="stepped", stepped_delay=2)
    ex = Executor(TrackerRobot(), cfg)
    ex.start_episode(0)
    drive_stepped(ex, ticks, lambda q: line_chunk(q.obs_step, START + [0, 0.01 * q.obs_step, 0], [0, 0.01, 0]))
    return ex, cfg


def test_an_executed_episode_round_trips(tmp_path):
    ex, cfg = _episode()
    obstacles = [
        {
            "kind": "box",
            "pos": np.array([0.5, 0.0, 0.1]),
            "quat": np.array([1.0, 0, 0, 0]),
            "size": np.array([0.05, 0.05, 0.1]),
        }
    ]
    log = EpisodeLog.from_executor(ex.executed_log(), ex.boundaries, cfg.T_f, obstacles)
    assert log.n_commands == 400 and log.n_boundaries == len(ex.boundaries) > 3
    assert log.cmd.shape == (400, 10) and log.committed.shape == (log.n_boundaries, cfg.T_f, 10)
    assert np.all(log.delta == 2) and log.accepted.all()
    log.save(tmp_path / "episode_0000.npz")
    back = EpisodeLog.load(tmp_path / "episode_0000.npz")
    assert back.schema == SCHEMA_VERSION
    for name in (
        "t",
        "tau",
        "step",
        "cmd",
        "ee_pos",
        "chunk",
        "flags",
        "request_id",
        "obs_step",
        "effect",
        "delta",
        "accepted",
        "new",
        "goal",
        "refined",
        "arrival",
        "latency_ms",
    ):
        a, b = getattr(log, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), name
    assert np.array_equal(log.committed, back.committed, equal_nan=True)
    assert back.source.tolist() == log.source.tolist()
    assert back.obstacles == [
        {"kind": "box", "pos": [0.5, 0.0, 0.1], "quat": [1.0, 0, 0, 0], "size": [0.05, 0.05, 0.1]}
    ]


def test_boundaries_keep_the_stage_times_their_chunks_carry():
    ex, cfg = _episode(100)
    b = list(ex.boundaries)
    b[0] = dataclasses.replace(b[0], meta={"inference_ms": 80.0, "plan_ms": 12.5, "refine_ms": 30.0})
    b[1] = dataclasses.replace(b[1], meta={"inference_ms": "bad"})
    log = EpisodeLog.from_executor(ex.executed_log(), b, cfg.T_f)
    assert log.latency_ms.shape == (len(b), 3)
    assert log.latency_ms[0].tolist() == [80.0, 12.5, 30.0]
    assert np.isnan(log.latency_ms[1:]).all()  # none carried, or not a number
    assert np.all(np.diff(log.arrival) > 0) and np.all(log.arrival <= log.effect)  # in steps


def test_old_logs_load_and_newer_ones_are_refused_by_name(tmp_path):
    ex, cfg = _episode(200)
    arrays = EpisodeLog.from_executor(ex.executed_log(), ex.boundaries, cfg.T_f).to_arrays()
    old = {k: v for k, v in arrays.items() if k not in ("schema", "log_t", "log_step", "b_source")}
    np.savez(tmp_path / "old.npz", **old)
    log = EpisodeLog.load(tmp_path / "old.npz")
    assert log.schema == 1 and log.t is None and log.step is None and log.source is None
    assert np.array_equal(log.cmd, arrays["log_cmd"]) and log.obstacles == []
    np.savez(tmp_path / "new.npz", **{**arrays, "schema": np.array(SCHEMA_VERSION + 1)})
    with pytest.raises(ValueError, match=f"schema version {SCHEMA_VERSION + 1}.*1 to {SCHEMA_VERSION}"):
        EpisodeLog.load(tmp_path / "new.npz")
    with pytest.raises(ValueError, match="'b_committed'"):
        as_episode_log({k: v for k, v in arrays.items() if k != "b_committed"})
    with pytest.raises(ValueError, match="no "):
        EpisodeLog.load(tmp_path / "missing.npz")
