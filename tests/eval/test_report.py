"""Report writing from synthetic episode logs (lago/eval/report.py)."""

from __future__ import annotations

import io
import json
import struct
import zlib

import numpy as np
import pytest

from lago.eval import metrics as M
from lago.eval import report as R
from tests.eval.test_metrics import synthetic_episode

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _check_png(path) -> tuple[int, int]:
    """Parse the PNG chunk structure (CRC of every chunk); returns (width, height)."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name}: not a PNG"
    pos, types, size = 8, [], None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        typ = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n : pos + 12 + n])
        assert zlib.crc32(typ + body) & 0xFFFFFFFF == crc, f"{path.name}: bad CRC in {typ!r}"
        if typ == b"IHDR":
            size = struct.unpack(">II", body[:8])
        types.append(typ)
        pos += 12 + n
    assert types[0] == b"IHDR" and types[-1] == b"IEND" and b"IDAT" in types
    return size


def _write_run(d, specs):
    for i, (outcome, offset, sources) in enumerate(specs):
        a, s, _ = synthetic_episode(ep=i, outcome=outcome, offset=offset, sources=sources)
        np.savez_compressed(d / f"episode_{i:04d}.npz", **a)
        (d / f"episode_{i:04d}.json").write_text(json.dumps(s))


def test_write_report_creates_files(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    _write_run(run, [("success", 0.01, None), ("timeout", 0.03, ["policy", "planner", "planner", "policy"])])
    eps = [M.episode_metrics(a, s) for a, s in M.load_run(run)]
    agg = M.aggregate(eps)
    cmd = "lago eval --task pick_place --episodes 2"
    paths = R.write_report(run, eps, agg, title="synthetic run", command=cmd)
    assert set(paths) == {"summary_md", "summary_json", "delta_hist", "chunk_overlay", "trajectory"}
    for name in ("delta_hist", "chunk_overlay", "trajectory"):
        assert paths[name].name == f"{name}.png"
        w, h = _check_png(paths[name])
        assert w > 100 and h > 100
    md = paths["summary_md"].read_text()
    assert cmd in md and "# synthetic run" in md
    assert "| SR | 0.500 |" in md
    assert md.count("| timeout |") == 1 and "planner=2" in md
    doc = json.loads(paths["summary_json"].read_text())  # strict JSON (no NaN)
    assert doc["command"] == cmd and len(doc["episodes"]) == 2
    assert doc["aggregate"]["sr"] == pytest.approx(0.5)
    assert doc["aggregate"]["con_pos_m"] == pytest.approx(2 * 0.02)


def test_write_report_handles_no_success_and_out_dir(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    _write_run(run, [("failure", 0.02, None)])
    eps = [M.episode_metrics(a, s) for a, s in M.load_run(run)]
    agg = M.aggregate(eps)
    assert np.isnan(agg["atr_s"])
    out = tmp_path / "report"
    paths = R.write_report(run, eps, agg, title="t", command="c", out_dir=out)
    assert all(p.parent == out and p.stat().st_size > 0 for p in paths.values())
    assert json.loads(paths["summary_json"].read_text())["aggregate"]["atr_s"] is None
    with pytest.raises(ValueError, match="overlay_episode"):
        R.write_report(run, eps, agg, title="t", command="c", out_dir=out, overlay_episode=5)
    with pytest.raises(ValueError, match="aggregate"):
        R.write_report(run, eps, {"sr": 0.0}, title="t", command="c", out_dir=out)


def test_print_table_fixed_width():
    agg = {
        "episodes": 4,
        "sr": 0.75,
        "atr_s": 12.345,
        "con": 0.0123,
        "con_pos_m": 0.004,
        "isj": 25.5,
        "collisions": 1.0,
        "starvation": 0.0,
        "stale": 2.0,
        "con_space": "normalized",
        "sources": {"policy": 10},
    }
    buf = io.StringIO()
    text = R.print_table(agg, title="demo", file=buf)
    assert buf.getvalue() == text + "\n"
    lines = text.splitlines()
    assert lines[0] == "demo"
    assert len({len(line) for line in lines[1:]}) == 1  # every table row has the same width
    assert any("SR" in line and "0.750" in line for line in lines)
    assert any("ATR [s]" in line and "12.35" in line for line in lines)
    with pytest.raises(ValueError, match="aggregate"):
        R.print_table({"sr": 1.0}, file=buf)


@pytest.mark.parametrize(
    "ob, axes, expect_w, expect_h",
    [
        ({"kind": "box", "pos": [0.5, 0, 0.1], "quat": [1, 0, 0, 0], "size": [0.03, 0.05, 0.1]}, (0, 1), 0.06, 0.10),
        (
            {"kind": "box", "pos": [0.5, 0, 0.1], "quat": [2**-0.5, 0, 0, 2**-0.5], "size": [0.03, 0.05, 0.1]},
            (0, 1),
            0.10,
            0.06,
        ),
        ({"kind": "sphere", "pos": [0.5, 0, 0.2], "quat": [1, 0, 0, 0], "size": [0.04]}, (0, 2), 0.08, 0.08),
        ({"kind": "cylinder", "pos": [0.5, 0, 0.2], "quat": [1, 0, 0, 0], "size": [0.02, 0.15]}, (0, 2), 0.04, 0.30),
        ({"kind": "capsule", "pos": [0.5, 0, 0.2], "quat": [1, 0, 0, 0], "size": [0.02, 0.1]}, (0, 2), 0.04, 0.24),
    ],
)
def test_obstacle_outline_extents(ob, axes, expect_w, expect_h):
    pts = R.obstacle_outline(ob, axes)
    w, h = np.ptp(pts, axis=0)
    assert w == pytest.approx(expect_w, rel=0.02) and h == pytest.approx(expect_h, rel=0.02)
    with pytest.raises(ValueError, match="obstacle"):
        R.obstacle_outline({**ob, "kind": "torus"}, axes)
