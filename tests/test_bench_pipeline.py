"""``lago bench pipeline``: a short run on the deployed stack, and the stamp arithmetic."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np

from common.messages import ExecChunk, PlannedChunk, PolicyChunk
from lago.bench.pipeline import match_chunks
from tests.conftest import ROOT


def _policy(rid: int, stamp: int, episode: int = 0) -> PolicyChunk:
    return PolicyChunk(
        request_id=rid,
        episode=episode,
        obs_step=8 * rid,
        actions=np.zeros((16, 10), np.float32),
        goal=np.zeros(3, np.float32),
        variant="la_cfg",
        model_id="m",
        inference_ms=50.0,
        stamp_ns=stamp,
    )


def _planned(pc: PolicyChunk, stamp: int) -> PlannedChunk:
    base = {k: getattr(pc, k) for k in PolicyChunk.model_fields if k not in ("schema_version", "stamp_ns")}
    return PlannedChunk(**base, source="policy", trigger="free", plan_ms=2.0, plan_failed=False, stamp_ns=stamp)


def _exec(pl: PlannedChunk, stamp: int) -> ExecChunk:
    base = {k: getattr(pl, k) for k in PlannedChunk.model_fields if k not in ("schema_version", "stamp_ns")}
    return ExecChunk(**base, trajectory=None, samples=pl.actions, refine_ms=3.0, refine_failed=False, stamp_ns=stamp)


def test_match_chunks_uses_the_messages_stamps():
    ms = 1_000_000
    p1, p2, p3 = _policy(1, 100 * ms), _policy(2, 200 * ms), _policy(3, 300 * ms)
    p3b = _policy(3, 301 * ms)  # request 3 answered twice (a re-sent request): ambiguous, left out
    q1, q2, q3 = _planned(p1, 104 * ms), _planned(p2, 203 * ms), _planned(p3, 303 * ms)
    e1, e2, e3 = _exec(q1, 110 * ms), _exec(q2, 220 * ms), _exec(q3, 310 * ms)
    rows = match_chunks(
        [(0, p1), (0, p2), (0, p3), (0, p3b)],
        [(0, q1), (0, q2), (0, q3)],
        [(111 * ms, e1), (222 * ms, e2), (311 * ms, e3)],
    )
    assert [r["key"] for r in rows] == [(0, 1), (0, 2)]
    assert [r["added_ms"] for r in rows] == [11.0, 22.0]
    assert rows[0]["to_planned_ms"] == 4.0 and rows[0]["to_exec_ms"] == 6.0 and rows[0]["last_hop_ms"] == 1.0
    # chunks whose answer left before the measurement began are not counted
    assert [
        r["key"]
        for r in match_chunks(
            [(0, p1), (0, p2)], [(0, q1), (0, q2)], [(111 * ms, e1), (222 * ms, e2)], since_ns=150 * ms
        )
    ] == [(0, 2)]


def test_short_run_on_the_deployed_stack():
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAGO_")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    r = subprocess.run(
        [sys.executable, "-m", "lago.cli", "bench", "pipeline", "--seconds", "4", "--json"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1, r.stdout
    d = json.loads(lines[0])
    assert d["n"] >= 1
    for k in ("added_p50_ms", "added_p95_ms"):
        assert math.isfinite(d[k]) and d[k] > 0, d
    assert d["added_p50_ms"] <= d["added_p95_ms"]
    for part in ("to_planned", "to_exec", "last_hop"):
        assert d["breakdown"][part]["p50_ms"] > 0, d["breakdown"]
    # the deployed stack file's services, realtime clock
    svc = d["config"]["services"]
    assert svc["robot_sim"]["clock"] == "realtime" and svc["planner"]["mode"] == "goal"
    assert d["config"]["stack"] == "config/stack.yaml"
