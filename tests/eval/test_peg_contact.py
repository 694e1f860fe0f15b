"""``scripts/peg_contact.py`` measures a peg policy's offset from the hole where the peg meets
the socket. Driven by the scripted expert (which inserts on every seed), it must find the
socket and report offsets inside the hole's 1.5 mm clearance."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_PATH = Path(__file__).resolve().parents[2] / "scripts" / "peg_contact.py"
_spec = importlib.util.spec_from_file_location("peg_contact", _PATH)
peg_contact = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(peg_contact)


def test_the_expert_reaches_the_socket_inside_the_clearance():
    from services.robot_sim.sim import SimRobot

    sim = SimRobot("peg_insertion", seed=3)
    rows = peg_contact.contact_offsets(peg_contact.ExpertPolicy(sim), episodes=2, seed=3, T_a=1, sim=sim)
    assert [r["seed"] for r in rows] == [3, 4]
    for row in rows:  # the expert is re-planned for every episode
        assert row["success"] and 0.0 <= row["offset_mm"] < 1.5 and 0.0 <= row["commanded_mm"] < 1.5
        # the expert grasps the peg upright and keeps it so (a tilted peg cannot enter the hole)
        assert 0.0 <= row["lift_tilt_deg"] < 5.0 and 0.0 <= row["tilt_deg"] < 5.0
        # it closes on the peg's axis, above its centre, nearly at rest
        assert row["grasp_xy_mm"] < 2.0 and 15.0 < row["grasp_dz_mm"] < 35.0 and row["grasp_speed_mm_s"] < 20.0
    rows = rows[:1]
    s = peg_contact.summary(rows + [{"seed": 4, "success": False}])
    assert (s["episodes"], s["successes"], s["reached_socket"]) == (2, 1, 1)
    assert s["success"] == s["all"] and set(s["failure"].values()) == {None}


class _HoldHand:
    """Commands the newest observation's hand, shifted sideways by ``dx``: near the socket the
    expert descends straight down, so its horizontal error is about ``dx``."""

    n_obs_steps = 2

    def __init__(self, dx: float):
        self.dx = dx

    def predict(self, obs, future=None, **_):
        import numpy as np

        a = np.zeros((16, 10), np.float32)
        a[:, :3] = obs[-1, 0:3] + [self.dx, 0.0, 0.0]
        return a, np.zeros(3, np.float32)


def test_open_loop_error_near_the_socket_is_measured_on_the_demonstrations(tmp_path):
    import pytest

    from services.robot_sim.collect import collect

    data = tmp_path / "peg"
    collect("peg_insertion", 2, data, progress=False)
    still = peg_contact.near_socket_error(_HoldHand(0.0), str(data), n=40)
    off = peg_contact.near_socket_error(_HoldHand(0.005), str(data), n=40)
    assert still["windows"] == off["windows"] > 0
    assert still["median_mm"] < 1.0 and 4.0 < off["median_mm"] < 6.0
    collect("pick_place", 1, tmp_path / "pick", progress=False)
    with pytest.raises(ValueError, match="not peg_insertion"):
        peg_contact.near_socket_error(_HoldHand(0.0), str(tmp_path / "pick"))
