"""Observations with images from a thread other than the one that built the robot (as robot_sim
resets in its main thread and observes in the control thread)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from services.robot_sim.sim import SimRobot, rendering_available

pytestmark = pytest.mark.skipif(not rendering_available(), reason="no offscreen GL in this environment")


def test_images_render_in_another_thread_and_close_twice():
    sim = SimRobot("pick_place", seed=0, images=True, cameras=("ext0", "wrist"), image_size=32)
    first = sim.observe()  # this thread's renderer
    out: dict = {}

    def control_thread() -> None:
        try:
            out["obs"] = sim.observe()
        except Exception as exc:  # noqa: BLE001 - reported below
            out["error"] = exc

    t = threading.Thread(target=control_thread)
    t.start()
    t.join(60)
    assert "error" not in out, out.get("error")
    imgs = out["obs"].images
    assert set(imgs) == {"ext0", "wrist"} and imgs["wrist"].shape == (32, 32, 3) and imgs["wrist"].dtype == np.uint8
    np.testing.assert_array_equal(imgs["ext0"], first.images["ext0"])  # the same scene, the same image
    sim.close()
    sim.close()
