"""The committed plan: what the robot is to follow, per step time.

Plain chunks are committed as one action per integer step (``values``), linearly interpolated
between steps; a refined chunk is also committed as a :class:`Span` of its continuous
trajectory, which is what is evaluated where it is in force. A new chunk replaces everything
from its effect step on (the splice); steps well in the past are pruned.

Not thread-safe by itself: the executor calls it with its lock held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from common.exec_config import ExecutorConfig
from common.exec_intake import Arrival
from common.exec_requests import Pending
from common.exec_types import EPS, BoundaryRecord
from common.robot import ACTION_DIM
from common.trajectory import Trajectory, plan_pva


@dataclass
class Span:
    """A refined trajectory in the plan, in force for start <= τ (< end, or <= end if closed)."""

    start: float
    end: float
    closed: bool
    traj: Trajectory
    chunk: int


class CommittedPlan:
    """The committed actions and trajectories of one episode."""

    def __init__(self) -> None:
        self.values: dict[int, np.ndarray] = {}  # committed action per integer step
        self.chunk_of: dict[int, int] = {}  # the request id that committed each step
        self.spans: list[Span] = []
        self.ever_committed = False  # starvation is only possible after a first commit
        self.newest = -1  # the newest request id committed
        self.goal: np.ndarray | None = None  # the latest accepted goal
        self.spliced = False  # a chunk was committed since the flag was last taken

    def clear(self) -> None:
        """Drop everything committed (a driver fault)."""
        self.values.clear()
        self.chunk_of.clear()
        self.spans = []

    # ------------------------------------------------------------------ reading
    def slice(self, start: int, length: int) -> np.ndarray | None:
        """(length, 10) the committed actions for steps start.., or None if any is missing."""
        rows = [self.values.get(k) for k in range(start, start + length)]
        if any(r is None for r in rows):
            return None
        return np.stack(rows).astype(np.float64)

    def rows(self, start: int, length: int) -> np.ndarray:
        """Up to ``length`` committed actions from step ``start`` on, up to the first gap."""
        rows = []
        for k in range(start, start + length):
            v = self.values.get(k)
            if v is None:
                break
            rows.append(v)
        return np.stack(rows) if rows else np.zeros((0, ACTION_DIM))

    def steps_ahead(self, start: int, limit: int) -> int:
        """How many consecutive steps from ``start`` on are committed (at most ``limit``)."""
        n = 0
        while n < limit and start + n in self.values:
            n += 1
        return n

    def trajectory_of(self, chunk: int) -> Trajectory | None:
        """The refined trajectory a chunk committed (the newest span of it), or None."""
        for sp in reversed(self.spans):
            if sp.chunk == chunk:
                return sp.traj
        return None

    def value(self, tau: float) -> tuple[np.ndarray | None, int]:
        """(the plan at step time τ, the chunk that committed it), or (None, -1)."""
        for sp in reversed(self.spans):
            if sp.start - EPS <= tau and (tau < sp.end or (sp.closed and tau <= sp.end + EPS)):
                return sp.traj.evaluate(min(max(tau, sp.start), sp.end)), sp.chunk
        k = int(math.floor(tau + EPS))
        f = tau - k
        a = self.values.get(k)
        if a is None:
            return None, -1
        if f <= EPS:
            return a, self.chunk_of.get(k, -1)
        b = self.values.get(k + 1)
        if b is None:
            return None, -1
        return a + (b - a) * f, self.chunk_of.get(k, -1)

    def value_and_previous(self, tau: float, back: float):
        """(value at τ, chunk, value ``back`` steps earlier or None): one evaluation for a
        trajectory in force at both; None for the earlier value otherwise."""
        for sp in reversed(self.spans):
            if sp.start - EPS <= tau and (tau < sp.end or (sp.closed and tau <= sp.end + EPS)):
                t1 = min(max(tau, sp.start), sp.end)
                if tau - back >= sp.start - EPS:
                    both = sp.traj.evaluate(np.array([max(tau - back, sp.start), t1]))
                    return both[1], sp.chunk, both[0]
                return sp.traj.evaluate(t1), sp.chunk, None
        v, c = self.value(tau)
        return v, c, None

    def ahead(self, tau: float) -> bool:
        """True when a committed plan starts within the current step (not starvation)."""
        k = int(math.floor(tau + EPS)) + 1
        return k in self.values or any(sp.start > tau for sp in self.spans)

    def pva(self, step: int) -> np.ndarray | None:
        """(3, 10) value, velocity, acceleration at ``step`` of the chunk in force there (its
        trajectory or the committed actions: ``plan_pva``, the rule ``ExecState`` applies); None:
        nothing there. The chunk in force, not the one the last command came from: a realtime
        request is often made at the step where the previous answer takes effect, and its
        announced start read from the older chunk made the plan jump at every such splice."""
        _, chunk = self.value(float(step))
        return plan_pva(step, self.trajectory_of(chunk), self.values.get)

    # ------------------------------------------------------------------ changing
    def commit(self, arr: Arrival, effect: int, p: Pending | None, cfg: ExecutorConfig) -> BoundaryRecord:
        """Take in an answer at ``effect`` (its trajectory's own start when later): the boundary
        record, and, unless stale (δ > usable, or nothing left to cover), the splice."""
        held = self._first_answer_shift(arr, effect, p, cfg)
        if held:
            traj0 = arr.trajectory
            arr = replace(
                arr,
                obs_step=arr.obs_step + held,
                trajectory=None if traj0 is None else replace(traj0, t0=traj0.t0 + held),
            )
        t = arr.obs_step
        traj = arr.trajectory
        if traj is not None:
            effect = max(effect, int(math.ceil(traj.t0 - EPS)))
        delta = effect - t
        steps_new = np.arange(t, t + cfg.T_p)
        if traj is not None:
            last = min(int(math.floor(traj.t_end + EPS)), t + cfg.T_p - 1)
            covered = np.arange(effect, last + 1)
            new_first = (
                arr.actions[: cfg.T_f].copy()
                if arr.actions is not None
                else traj.evaluate(steps_new[: cfg.T_f].astype(np.float64))
            )
        else:
            covered = np.arange(effect, t + cfg.T_p)
            new_first = arr.actions[: cfg.T_f].copy()
        stale = delta > cfg.usable or covered.size == 0
        # only one request is in flight, so the plan for steps t.. is what it was at request time
        committed_before = self.slice(t, cfg.T_f)
        if committed_before is None and p is not None and p.aligned is not None:
            committed_before = p.aligned.copy()
        rec = BoundaryRecord(
            request_id=arr.request_id,
            obs_step=t,
            effect_step=effect,
            delta=delta,
            accepted=not stale,
            arrival_step_time=arr.arrival_step_time,
            committed=committed_before,
            condition=None if p is None or p.condition is None else p.condition.copy(),
            new=new_first,
            goal=arr.goal.copy(),
            refined=traj is not None,
            meta=arr.meta,
            held=held,
        )
        if stale:
            return rec
        self.newest = max(self.newest, arr.request_id)
        announced = None if p is None else p.request.effect_step
        if (
            traj is not None
            and cfg.late_join_steps > 0
            and announced is not None
            and abs(traj.t0 - announced) < EPS
            and announced < effect < traj.t_end
        ):
            # late: the answer started at its announced step, from the plan's state there; join
            # it to where the plan is now instead of jumping there. (A trajectory that starts
            # elsewhere, such as the refiner's bypass from the observation step, is spliced as
            # it is.)
            here = self.pva(effect)
            if here is not None and here.shape == (3, traj.dim):
                try:
                    joined = traj.joined(float(effect), here, cfg.late_join_steps)
                except ValueError:
                    joined = None
                # the blend of a wild answer can overshoot: keep the intake's bound on the values
                # (ExecState carries them), else splice the answer as it is
                jv = None if joined is None else joined.evaluate(covered.astype(np.float64))
                if jv is not None and np.all(np.isfinite(jv)) and float(np.max(np.abs(jv))) <= cfg.action_abs_max:
                    traj = joined
        if traj is not None:
            vals = traj.evaluate(covered.astype(np.float64))
            span = Span(float(effect), min(traj.t_end, float(t + cfg.T_p - 1)), True, traj, arr.request_id)
        else:
            vals = arr.actions[effect - t :]
            span = None
        self.splice(effect, covered.tolist(), vals, arr.request_id, span)
        self.goal = arr.goal.copy()
        return rec

    def _first_answer_shift(self, arr: Arrival, effect: int, p: Pending | None, cfg: ExecutorConfig) -> int:
        """How many steps the episode's first answer is shifted later (``first_answer_waits``):
        its lateness past the step its request announced (its own step when none), so that it
        drops the actions an answer on time would drop, and no more. 0 for any other answer."""
        if cfg.mode != "realtime" or not cfg.first_answer_waits or self.ever_committed:
            return 0
        announced = None if p is None else p.request.effect_step
        base = arr.obs_step if announced is None else max(announced, arr.obs_step)
        if arr.trajectory is not None:
            base = max(base, int(math.ceil(arr.trajectory.t0 - EPS)))
        return max(0, effect - base)

    def splice(self, effect: int, steps: list[int], vals, chunk: int, span: Span | None = None) -> None:
        """Replace everything from step ``effect`` on by chunk ``chunk``: ``vals[i]`` at
        ``steps[i]``, and the trajectory ``span`` in force from ``span.start`` when given."""
        for k in [k for k in self.values if k >= effect]:
            del self.values[k]
            self.chunk_of.pop(k, None)
        spans = []
        for sp in self.spans:
            if sp.start >= effect:
                continue
            if sp.end > effect or (sp.closed and sp.end >= effect):
                sp = Span(sp.start, float(effect), False, sp.traj, sp.chunk)
            spans.append(sp)
        if span is not None:
            spans.append(span)
        for k, v in zip(steps, vals):
            self.values[k] = np.array(v, dtype=np.float64)
            self.chunk_of[k] = chunk
        self.spans = spans
        self.ever_committed = True
        self.spliced = True

    def prune(self, step: int) -> None:
        """Forget steps before ``step - 2`` (interpolation needs floor(τ), A^c needs >= t)."""
        old = [k for k in self.values if k < step - 2]
        for k in old:
            del self.values[k]
            self.chunk_of.pop(k, None)
        self.spans = [sp for sp in self.spans if sp.end >= step - 2]
