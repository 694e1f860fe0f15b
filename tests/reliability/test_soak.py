"""``lago soak``: the measuring helpers (fast), and the soak itself (slow: LAGO_SLOW=1)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from common.episode_log import EpisodeLog
from common.execution import FLAG_STARVING
from lago import soak


def test_rss_is_read_from_proc():
    mb = soak.rss_mb(os.getpid())
    assert mb is not None and 10 < mb < 10_000
    assert soak.rss_mb(None) is None
    assert soak.rss_mb(2**22 + 12345) is None  # no such process


def test_period_error_and_starvation_from_episode_logs(tmp_path):
    n = 1000
    tau = np.arange(n) / 10.0
    t = np.arange(n) * 0.01
    t[500:] += 0.004  # one tick 4 ms late
    tau = np.delete(tau, [700, 701])  # a skipped pair of ticks: still one period each
    t = np.delete(t, [700, 701])
    flags = np.zeros(tau.size, np.int64)
    flags[100:130] = FLAG_STARVING
    EpisodeLog(
        cmd=np.zeros((tau.size, 10)),
        committed=np.zeros((0, 4, 10)),
        new=np.zeros((0, 4, 10)),
        delta=np.zeros(0, int),
        accepted=np.zeros(0, bool),
        t=t,
        tau=tau,
        flags=flags,
    ).save(tmp_path / "episode_0000.npz")
    (tmp_path / "episode_0000.json").write_text(json.dumps({"episode": 0, "starvation": 1}))
    err = soak.period_errors(tmp_path, 0.01)
    assert err.size == tau.size - 1
    assert np.max(err) == pytest.approx(0.004, abs=1e-9)
    assert np.median(np.abs(err)) < 1e-12
    assert soak.starvation(tmp_path) == (1, 1, 30)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_soak_has_no_growth_restarts_or_starvation(tmp_path):
    minutes = float(os.environ.get("LAGO_SOAK_MINUTES", "10"))
    rep = soak.run_soak(minutes, 5.0, tmp_path / "soak.json", tmp_path / "soak.png", None, progress=False)
    assert rep["episodes"] >= 1
    for name, s in rep["services"].items():
        assert s["restarts"] == 0, (name, s)
        assert s["growth_mb"] < 50.0, (name, s)
    assert rep["starvation_events"] == 0
    assert rep["period_error_ms"]["p99"] < 10.0
