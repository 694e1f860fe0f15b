"""The fault latch file of a non-simulated robot (services/robot_sim/latch.py)."""

from __future__ import annotations

from services.robot_sim.latch import FaultLatch


def test_a_process_that_died_mid_episode_restarts_latched(tmp_path):
    path = tmp_path / "r1" / "fault.json"
    first = FaultLatch(path)
    assert first.restore() is None and not first.status().latched
    first.mark_running(3)  # ... and the process dies here
    again = FaultLatch(path)
    rec = again.restore()
    assert rec["kind"] == "exited" and rec["episode"] == 3 and "episode 3" in rec["reason"]
    st = again.status()
    assert st.latched and st.kind == "exited" and st.episode == 3
    again.clear()
    assert not path.exists() and FaultLatch(path).restore() is None


def test_a_latched_fault_persists_until_cleared_and_a_clean_end_leaves_nothing(tmp_path):
    path = tmp_path / "fault.json"
    latch = FaultLatch(path)
    latch.mark_running(0)
    latch.ended_cleanly()
    assert not path.exists()
    latch.latch({"state": "fault", "call": "read_state", "kind": "raised", "episode": 1, "reason": "bus timeout"})
    restarted = FaultLatch(path)
    assert restarted.restore()["reason"] == "bus timeout" and restarted.status().call == "read_state"
    path.write_text("{not json")
    assert "unreadable fault file" in FaultLatch(path).restore()["reason"]
