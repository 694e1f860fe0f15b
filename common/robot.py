"""The interface every robot implements: the MuJoCo simulator, the ideal-arm driver, real hardware.

The executor (``common/execution.py``) is the only caller. It runs the control loop at
``control_hz`` and, on every tick, reads the state, sends one command and advances the robot by
one control period. A simulator integrates physics inside :meth:`Robot.advance`; a hardware driver
returns at once because the world moves by itself (the executor then sleeps to the next tick).

Units and frames: SI, the robot base frame (x forward, z up, table top at z = 0). A command is the
10-D action ``[pos(3), rot6d(6), gripper(1)]`` (see ``common.geometry``), already clamped by the
executor to the workspace and the velocity/acceleration limits; the driver must still refuse
anything non-finite.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from common.config import DEFAULT_TIMING

ACTION_DIM = 10


def check_action(action) -> np.ndarray:
    """A driver's ``command`` argument as a float64 copy, or a ValueError naming what is wrong
    (shape, non-finite values, a zero rot6d column)."""
    a = np.array(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("action contains non-finite values")
    if np.linalg.norm(a[3:6]) < 1e-6 or np.linalg.norm(a[6:9]) < 1e-6:
        raise ValueError("action rot6d columns must be non-zero")
    return a


@dataclass(frozen=True)
class RobotState:
    """What the executor needs each tick."""

    ee_pos: np.ndarray  # (3,) m
    ee_rot6d: np.ndarray  # (6,)
    ee_vel: np.ndarray  # (3,) m/s, linear velocity of the end effector
    gripper: float  # opening in [0, 1], 0 = closed

    def as_action(self) -> np.ndarray:
        """The state written as an action vector (what 'hold here' commands)."""
        return np.concatenate([self.ee_pos, self.ee_rot6d, [self.gripper]]).astype(np.float64)


@dataclass(frozen=True)
class Observation:
    """One observation step: a low-dim vector and optional camera images (uint8 HxWx3)."""

    lowdim: np.ndarray  # (D_o,) float32
    images: dict[str, np.ndarray] = field(default_factory=dict)


class Robot(ABC):
    """A robot under the executor's control (see module docstring for the contract)."""

    #: control-loop rate the robot expects, Hz
    control_hz: float = DEFAULT_TIMING.control_hz

    @abstractmethod
    def read_state(self) -> RobotState:
        """Current end-effector state."""

    @abstractmethod
    def observe(self) -> Observation:
        """The policy's observation at the current instant."""

    @abstractmethod
    def command(self, action: np.ndarray) -> None:
        """Set the end-effector pose target and gripper for the current control tick."""

    @abstractmethod
    def advance(self) -> None:
        """Let one control period pass (simulators integrate; hardware returns immediately)."""

    @property
    def is_simulated(self) -> bool:
        """True when :meth:`advance` integrates time itself (no wall-clock sleeping needed)."""
        return False

    def arm_parts(self) -> list[dict]:
        """The parts of the arm beyond the hand that must keep clear of obstacles, for the
        current configuration: capsules ``{"name", "a", "b", "radius"}`` with ``a``, ``b``
        offsets from the TCP in world axes (m). Sent with the scene (about 1 Hz); the planner
        keeps every part clear. The default, none, keeps the planner's hand sphere clear only.
        """
        return []

    def close(self) -> None:  # pragma: no cover - default no-op
        """Release resources (viewer, connections)."""
