"""The demo's closing lines name files that exist: the video names are robot_sim's own.

robot_sim's real video writer (MuJoCo render + imageio) writes one frame per episode, for a
three-episode run and a one-episode run; every path ``report_lines`` prints must then exist.
"""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

from common.config import load_config
from lago.demo import report_lines, video_paths


@pytest.fixture
def sim_service(tmp_path):
    from services.robot_sim.server import RobotSimService

    svc = RobotSimService(load_config(None, env={}), {"task": "pick_place", "record": str(tmp_path / "demo.mp4")})
    yield svc
    svc.close()


def _printed_paths(lines: list[str]) -> list[str]:
    out = []
    for line in lines:
        key, _, rest = line.partition(": ")
        if key in ("summary", "plots", "video") and not re.match(r"(off|not written|\d+ of \d+)", rest):
            out += rest.split(", ")
    return out


def test_printed_paths_exist(sim_service, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "summary.md").write_text("# run\n")
    (tmp_path / "delta_hist.png").write_bytes(b"\x89PNG")
    qpos = [np.array(sim_service.robot.data.qpos)]
    for episodes in (3, 1):
        sim_service.runner.p = sim_service.p.model_copy(update={"episodes": episodes})
        for ep in range(episodes):
            sim_service.runner.write_video(qpos, ep)
        lines = report_lines(tmp_path, tmp_path / "demo.mp4", episodes)
        printed = _printed_paths(lines)
        assert not any("not written" in line for line in lines), lines
        assert len([p for p in printed if p.endswith(".mp4")]) == episodes, lines
        assert "summary.md" in printed and "delta_hist.png" in printed, lines
        for p in printed:
            assert os.path.exists(p), (p, lines)
    assert sorted(q.name for q in tmp_path.glob("*.mp4")) == [
        "demo.mp4",
        "demo_000.mp4",
        "demo_001.mp4",
        "demo_002.mp4",
    ]


def test_missing_files_are_reported_not_printed_as_paths(tmp_path):
    lines = report_lines(tmp_path, tmp_path / "demo.mp4", 3)
    assert _printed_paths(lines) == []
    assert any(line.startswith("summary: not written") for line in lines)
    assert any(line.startswith("video: 3 of 3 not written") for line in lines)
    assert report_lines(tmp_path, None, 3)[-1] == "video: off"
    assert video_paths(None, 3) == []
    assert [p.name for p in video_paths("runs/demo/demo.mp4", 2)] == ["demo_000.mp4", "demo_001.mp4"]
