"""The whole stack as five processes over Zenoh: a short stepped rollout with the shipped checkpoint.

The shipped checkpoint succeeds in most stepped episodes (README), and a stepped run is
reproducible, so three episodes must hold at least one success. Beyond that the test checks the
pipeline: episodes finish, every executed chunk went through the planner and the refiner,
commands stay finite, and the report is written.
"""

from __future__ import annotations

import json

import numpy as np

from lago.eval.metrics import load_run
from lago.eval.run import DEFAULT_CHECKPOINT, EvalSpec, run_eval


def test_stepped_rollout_through_all_five_processes(tmp_path):
    spec = EvalSpec(
        task="pick_place",
        checkpoint=str(DEFAULT_CHECKPOINT),
        planner="goal",
        refiner="on",
        clock="stepped",
        delay=1,
        episodes=3,
        seed=1000,
        name="e2e",
    )
    agg, per_ep, run_dir = run_eval(spec, tmp_path, live=False)
    assert agg["episodes"] == 3
    assert any(e["outcome"] == "success" for e in per_ep), [e["outcome"] for e in per_ep]
    assert all(e["outcome"] in ("success", "failure", "timeout") for e in per_ep), [e["outcome"] for e in per_ep]
    for log, summary in load_run(run_dir / "episodes"):
        acc = log.accepted
        assert acc.sum() >= 3
        # every executed chunk came through the planner (it sets the source) and the refiner
        assert set(log.source[acc].tolist()) <= {"policy", "planner", "local_filter"}
        # every chunk came through the refiner; one whose solution it could not send (it overshot
        # the wire bounds) is passed through unrefined and flagged, which must stay rare
        assert log.refined[acc].mean() >= 0.9, log.refined[acc]
        assert np.isfinite(log.cmd).all()
        # each chunk's stage times reached the log (what a late answer spent where)
        assert np.isfinite(log.latency_ms[acc]).all() and (log.arrival >= log.obs_step).all()
        assert summary["requests_lost"] >= 0
    # the services' own counts, for what the episode logs cannot show (a message lost on the way)
    tele = json.loads((run_dir / "telemetry.json").read_text())
    assert {"inference", "planner", "refiner", "robot_sim"} <= set(tele)
    assert tele["planner"]["counters"].get("rx/chunk/policy", 0) > 0
    assert (run_dir / "summary.md").exists() and (run_dir / "delta_hist.png").exists()
