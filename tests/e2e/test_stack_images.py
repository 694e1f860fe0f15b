"""The image policy through all five processes: robot_sim renders the cameras its checkpoint
names, the requests carry them, and inference answers from them (it refuses a request without
them, so an episode that ends with chunks accepted has been driven by the images).

The shipped image checkpoint reads no object pose (``--obs-features proprio``): the cube and
the pad are seen, not told.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lago.eval.metrics import load_run
from lago.eval.run import EvalSpec, camera_params, run_eval

IMAGE_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "pick_place_img_la_cfg"


def test_stepped_rollout_with_the_image_policy(tmp_path):
    from services.robot_sim.sim import rendering_available

    if not rendering_available():
        pytest.skip("offscreen rendering unavailable")
    cams = camera_params(str(IMAGE_CHECKPOINT))
    assert cams["images"] and "wrist" in cams["cameras"], cams
    model = json.loads((IMAGE_CHECKPOINT / "config.json").read_text())["model"]
    assert model["obs_features"] == "proprio" and model["obs_dim"] == 10  # no object pose in its input
    spec = EvalSpec(
        task="pick_place",
        checkpoint=str(IMAGE_CHECKPOINT),
        planner="none",
        refiner="on",
        clock="stepped",
        delay=3,
        episodes=2,
        seed=1000,
        name="e2e_img",
    )
    agg, per_ep, run_dir = run_eval(spec, tmp_path, live=False)
    assert agg["episodes"] == 2
    assert all(e["outcome"] in ("success", "failure", "timeout") for e in per_ep), [e["outcome"] for e in per_ep]
    for log, _ in load_run(run_dir / "episodes"):
        acc = log.accepted
        assert acc.sum() >= 3 and set(log.source[acc].tolist()) == {"policy"}
        assert np.isfinite(log.cmd).all()
    tele = json.loads((run_dir / "telemetry.json").read_text())
    # requests were answered, and none refused for lacking the images the policy needs
    inf = tele["inference"]["counters"]
    assert inf.get("chunks", 0) > 0 and inf.get("rejected_requests", 0) == 0, inf
