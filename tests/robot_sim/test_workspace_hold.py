"""The simulated hand stays inside the workspace box under hostile plans.

Plans made to leave the box (jumps between its corners and beyond, lines through each face at up
to twice v_max, random far targets) go through the executor's command path with the shipped
limits and drive the MuJoCo arm; the measured TCP must stay inside [workspace_lo,
workspace_hi] within 1 mm. The plans and the driving loop are ``scripts/workspace_hold.py``'s
(the longer measurement in reports/reliability.md). Fixed seeds, 3 s of simulated time each.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[2] / "scripts" / "workspace_hold.py"
_spec = importlib.util.spec_from_file_location("workspace_hold", _PATH)
workspace_hold = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(workspace_hold)

TOL = 1e-3  # m


@pytest.mark.parametrize("kind", workspace_hold.KINDS)
def test_hand_stays_inside_the_workspace(kind):
    res = workspace_hold.measure(workspace_hold.DEFAULT_LIMITS.a_face, False, seeds=(0, 1), seconds=3.0, kinds=(kind,))
    ee, cmd, seed, _ = res[kind]
    assert cmd == 0.0, f"{kind}: a command {cmd * 1000:.2f} mm outside the box"
    assert ee <= TOL, f"{kind}, seed {seed}: the hand {ee * 1000:.2f} mm outside the box"
