"""The executor's episode record: one row per commanded tick, and the chunk boundaries.

Appending is all the control tick does here (Python lists, no arrays built); the arrays are made
when the log is read (:meth:`TickLog.arrays`).
"""

from __future__ import annotations

import numpy as np

from common.exec_types import BoundaryRecord
from common.robot import ACTION_DIM


class TickLog:
    """The per-tick log and the boundary records of one episode."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.tau: list[float] = []
        self.step: list[int] = []
        self.cmd: list[np.ndarray] = []
        self.ee_pos: list[np.ndarray] = []
        self.chunk: list[int] = []
        self.flags: list[int] = []
        self.boundaries: list[BoundaryRecord] = []

    def append(
        self, t: float, tau: float, step: int, cmd: np.ndarray, ee_pos: np.ndarray, chunk: int, flags: int
    ) -> None:
        """One commanded tick; ``cmd`` and ``ee_pos`` are kept as given (not copied)."""
        self.t.append(t)
        self.tau.append(tau)
        self.step.append(step)
        self.cmd.append(cmd)
        self.ee_pos.append(ee_pos)
        self.chunk.append(chunk)
        self.flags.append(flags)

    def retime_last(self, t: float, pos: np.ndarray | None = None) -> None:
        """The last command left at ``t`` (realtime: when it was handed to the driver), at the
        position ``pos`` when given (carried there from where it was computed)."""
        self.t[-1] = t
        if pos is not None:
            cmd = self.cmd[-1].copy()
            cmd[0:3] = pos
            self.cmd[-1] = cmd

    def __len__(self) -> int:
        return len(self.t)

    def arrays(self) -> dict[str, np.ndarray]:
        """The log as arrays.

        ``t`` (M,) s since episode start when the command was sent (measured in realtime, nominal
        in stepped), ``tau`` (M,) step time, ``step`` (M,) int, ``cmd`` (M, 10) the command sent,
        ``ee_pos`` (M, 3) the measured end-effector position at the tick (before the command),
        ``chunk`` (M,) int request id of the chunk that produced the command (-1: hold), ``flags``
        (M,) int bit mask (see ``FLAG_NAMES``).
        """
        m = len(self.t)
        return {
            "t": np.asarray(self.t, dtype=np.float64),
            "tau": np.asarray(self.tau, dtype=np.float64),
            "step": np.asarray(self.step, dtype=np.int64),
            "cmd": np.stack(self.cmd) if m else np.zeros((0, ACTION_DIM)),
            "ee_pos": np.stack(self.ee_pos) if m else np.zeros((0, 3)),
            "chunk": np.asarray(self.chunk, dtype=np.int64),
            "flags": np.asarray(self.flags, dtype=np.int64),
        }
