"""A hardware-like driver that fails on purpose: the servo arm with one injected fault per episode.

Used by the fault tests through the launcher (``driver: tests.reliability.faulty_arm:FaultyServoArm``).
``faults`` lists one fault per episode, in order; each starts ``fault_after_s`` into the episode:

- ``read_state_raise``: ``read_state()`` raises (a lost encoder bus),
- ``read_state_nan``: ``read_state()`` returns a NaN position,
- ``command_raise``: ``command()`` raises (the controller refuses commands),
- ``command_slow``: ``command()`` blocks for ``slow_s`` (30 ms) before queueing,
- ``none``: no fault.
"""

from __future__ import annotations

import time

import numpy as np

from common.robot import RobotState
from services.robot_sim.ideal_arm import ServoArm

FAULTS = ("none", "read_state_raise", "read_state_nan", "command_raise", "command_slow")


class FaultyServoArm(ServoArm):
    def __init__(self, task_name: str, faults: list[str] = (), fault_after_s: float = 1.0, slow_s: float = 0.03, **kw):
        for f in faults:
            if f not in FAULTS:
                raise ValueError(f"faults: unknown fault {f!r} (known: {FAULTS})")
        self.faults = list(faults)
        self.fault_after_s = float(fault_after_s)
        self.slow_s = float(slow_s)
        super().__init__(task_name, **kw)

    def _active(self, name: str) -> bool:
        ep = self._resets - 1  # resets so far; the constructor's (0) is not an episode
        f = self.faults[ep] if 0 <= ep < len(self.faults) else "none"
        return f.startswith(name) and self.time >= self.fault_after_s and f or False

    def read_state(self) -> RobotState:
        f = self._active("read_state")
        if f == "read_state_raise":
            raise RuntimeError("encoder bus timeout (injected)")
        st = super().read_state()
        if f == "read_state_nan":
            return RobotState(np.array([np.nan, np.nan, np.nan]), st.ee_rot6d, st.ee_vel, st.gripper)
        return st

    def command(self, action) -> None:
        f = self._active("command")
        if f == "command_raise":
            raise RuntimeError("controller refused the command (injected)")
        if f == "command_slow":
            time.sleep(self.slow_s)
        super().command(action)
