"""Chunk intake: the checks on an answer's content and the step it takes effect at.

Pure functions: :func:`check_chunk` decides whether an answer's actions, trajectory and goal can
be used at all (shapes, finite, the wire bound, the trajectory's horizon); :func:`effect_step`
decides when an accepted answer takes effect on the control thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.exec_config import ExecutorConfig
from common.exec_types import EPS
from common.robot import ACTION_DIM
from common.trajectory import Trajectory


@dataclass
class Arrival:
    """An answer that passed the checks, waiting for the control thread."""

    request_id: int
    obs_step: int
    actions: np.ndarray | None
    trajectory: Trajectory | None
    goal: np.ndarray
    meta: dict
    arrival_step_time: float


def within_horizon(traj: Trajectory, obs_step: int, T_p: int) -> bool:
    """A chunk's trajectory starts within its own steps (obs_step - 1 .. obs_step + T_p) and
    lasts at most ``4 T_p`` steps: the refiner's start at the splice step and its length."""
    t0, t_end = float(traj.t0), float(traj.t_end)
    return math.isfinite(t0) and math.isfinite(t_end) and obs_step - 1 <= t0 <= obs_step + T_p and t_end <= t0 + 4 * T_p


def check_chunk(
    cfg: ExecutorConfig, obs_step: int, actions, trajectory, goal
) -> tuple[str | None, np.ndarray | None, np.ndarray]:
    """(rejection, actions, goal) for an answer to the request of step ``obs_step``.

    The rejection is None (usable), ``"rejected_invalid"`` or ``"rejected_horizon"`` (a
    well-formed trajectory far from the chunk's steps: never evaluated, the step ranges it would
    span are unbounded). ``actions`` as float64 (T_p, 10) or None; ``goal`` (3,), NaN when none
    was given (e.g. a policy without a goal head)."""
    ok = True
    acts = None
    if actions is not None:
        try:
            acts = np.array(actions, dtype=np.float64)
        except (TypeError, ValueError):
            ok = False
        else:
            ok = (
                acts.shape == (cfg.T_p, ACTION_DIM)
                and bool(np.all(np.isfinite(acts)))
                and float(np.max(np.abs(acts))) <= cfg.action_abs_max
            )
    if trajectory is not None:
        ok = ok and isinstance(trajectory, Trajectory) and trajectory.dim == ACTION_DIM
        if ok and not within_horizon(trajectory, obs_step, cfg.T_p):
            return "rejected_horizon", acts, np.full(3, np.nan)
        if ok:
            # the same sanity bound as plain actions, on its values at the chunk's steps
            vals = trajectory.evaluate(np.arange(obs_step, obs_step + cfg.T_p, dtype=np.float64))
            ok = bool(np.all(np.isfinite(vals))) and float(np.max(np.abs(vals))) <= cfg.action_abs_max
    if actions is None and trajectory is None:
        ok = False
    g = np.full(3, np.nan)
    if ok and goal is not None:
        try:
            g = np.array(goal, dtype=np.float64)
        except (TypeError, ValueError):
            ok = False
        else:
            ok = g.shape == (3,) and bool(np.all(np.isfinite(g)))
    return (None if ok else "rejected_invalid"), acts, g


def arrival_step(tau: float) -> int:
    """The first step an answer taken in at step time ``tau`` could drive: the next step start
    not yet commanded. Its latency (this minus its observation step) is what T_d estimates."""
    return int(math.ceil(tau - EPS))


def effect_step(announced: int | None, cfg: ExecutorConfig, step: int, tau: float) -> int | None:
    """The step an answer takes effect at when it is taken in at step time ``tau`` (in ``step``);
    None: not yet (stepped clock, its announced step is still ahead).

    ``announced``: the effect step its request announced (``Request.effect_step``), None when
    there is none or the request is no longer known or was abandoned: then it takes effect on
    arrival. With one, never before it (the planner and refiner started the answer there, from
    the plan's state there), and on arrival if that has passed. The stepped clock waits for it
    (the answer stays in the inbox); the realtime one commits the answer at once."""
    now = arrival_step(tau)
    if announced is None:
        return now
    if cfg.mode == "stepped" and announced > step:
        return None
    return max(announced, now)
