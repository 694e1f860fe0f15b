"""Goal-directed planning trigger (paper §III-D) as a pure, clock-free state machine.

Each inference cycle the caller passes the current time in seconds (any fixed origin; step time k
is t = k * Δt), the end-effector position, the predicted goal
ĝ_t, the collision scene and the policy's action chunk. The trigger

* hands control to the policy (``source="policy"``, reason ``"near_goal"``) when ĝ_t is within
  d_th and the swept-sphere line of sight to it is free;
* otherwise plans toward ĝ_t (reason ``"los_blocked"`` or ``"far_goal"``) and returns a T_p-step
  chunk whose positions follow the planned trajectory while orientation (rot6d) and gripper come
  from the policy chunk (``source="planner"``);
* with ``finish_plan``, keeps driving a plan that reached d_th until it has come to rest at its
  end (reason ``"finish_plan"``), so the policy takes over from a standstill above ĝ_t instead of
  from the middle of a fast approach;
* keeps that plan across cycles (receding horizon, reason ``"keep_plan"``) and re-plans only when
  ĝ_t moved by more than ``replan_goal_tol``, the remaining part of the kept plan now collides
  (the scene changed), or the plan has run out while the goal is still not handed back;
* when planning fails, passes the policy chunk through unchanged with ``flagged=True`` and reason
  ``"plan_failed"`` (the planner's own reason is in ``plan_reason``);
* with ``hold_goal_s`` > 0, when ĝ_t is blocked (the planner found no free point near it) while
  the last goal a plan reached for is not yet reached, plans toward that goal instead, for at
  most ``hold_goal_s`` and only while ĝ_t stays blocked (``goal_held``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from common.config import DEFAULT_TIMING
from services.planner.collision import Scene
from services.planner.ego import GOAL_PUSH_MARGIN, EgoParams, Limits, PlanResult, plan, push_out

__all__ = ["TriggerParams", "TriggerOutput", "GoalTrigger", "build_planned_chunk", "needs_planning"]

D_A = 10


@dataclass(frozen=True)
class TriggerParams:
    d_th: float = 0.15  # hand-back distance to the predicted goal (m)
    replan_goal_tol: float = 0.05  # re-plan when the goal moves more than this (m)
    dt: float = DEFAULT_TIMING.dt  # action period (s)
    #: chunk action k targets the plan at t + (k + lead_steps) * dt; the service hands the trigger
    #: the chunk from its splice step, whose time is t, so 0
    lead_steps: int = 0
    check_step: float = 0.01  # spatial step (m) of the kept-plan collision re-check
    #: plans end this far above ĝ (a pre-grasp / pre-place point, as in the demonstrations): the
    #: detour stays off the table, and the policy makes the final descent after the hand-back
    approach_height: float = 0.06
    #: hold the gripper where it was when the plan started: ĝ is where the next gripper event
    #: happens, so none belongs on the way there (a policy far from its demonstrations' states
    #: otherwise opened the gripper mid-carry and dropped the object)
    hold_gripper: bool = True
    #: hand back only once the plan has come to rest at its end (still subject to the goal and
    #: collision checks of a kept plan); False: the paper's rule, hand back as soon as d < d_th
    finish_plan: bool = False
    #: a blocked ĝ (inside an obstacle's clearance, no free point within the goal push) is
    #: replaced by the last goal a plan was found for, until the hand is within d_th of it, ĝ
    #: is no longer blocked, or this many seconds have passed (0: the paper's rule, no hold).
    #: Behind an obstacle, off its demonstrations, the goal head predicted points inside the
    #: obstacle between its two sides, and the policy's own chunks then stalled against it
    #: (docs/ARCHITECTURE.md, "A blocked goal"). Off until it is shown to raise success
    hold_goal_s: float = 0.0
    #: a kept plan found more than this far (m) from the hand at this cycle's plan time, but
    #: within it at an earlier time (at least one step, at most ``reanchor_window_s`` earlier),
    #: is followed from that time: the executor started its chunk late (the episode's first
    #: answer takes effect as if on time), and the plan would otherwise run ahead of the hand
    #: and its next chunk jump (0: off)
    reanchor_tol: float = 0.01
    reanchor_window_s: float = 1.6

    def __post_init__(self) -> None:
        if not (self.d_th > 0):
            raise ValueError(f"d_th must be positive, got {self.d_th}")
        if not (self.replan_goal_tol >= 0):
            raise ValueError(f"replan_goal_tol must be >= 0, got {self.replan_goal_tol}")
        if not (self.dt > 0):
            raise ValueError(f"dt must be positive, got {self.dt}")
        if self.lead_steps < 0:
            raise ValueError(f"lead_steps must be >= 0, got {self.lead_steps}")
        if not (0.0 <= self.approach_height < self.d_th):
            raise ValueError(f"approach_height must be in [0, d_th), got {self.approach_height}")
        if not (self.hold_goal_s >= 0):
            raise ValueError(f"hold_goal_s must be >= 0, got {self.hold_goal_s}")
        if not (self.reanchor_tol >= 0 and self.reanchor_window_s >= 0):
            raise ValueError(
                f"reanchor_tol and reanchor_window_s must be >= 0, got {self.reanchor_tol}, {self.reanchor_window_s}"
            )


@dataclass
class TriggerOutput:
    source: str  # "policy" | "planner"
    reason: str  # "near_goal" | "los_blocked" | "far_goal" | "keep_plan" | "finish_plan" | "plan_failed"
    chunk: np.ndarray  # (T_p, 10)
    flagged: bool = False  # True when planning was needed but failed (policy chunk passed through)
    replanned: bool = False
    replan_cause: str = ""  # "new" | "goal_moved" | "plan_collides" | "plan_expired" when replanned
    plan_reason: str = ""  # the planner's reason on failure
    d_goal: float = float("nan")
    los_free: bool = True
    plan: PlanResult | None = field(default=None, repr=False)
    #: the goal driven toward was the held one, not ĝ_t (``TriggerParams.hold_goal_s``)
    goal_held: bool = False
    #: seconds the kept plan's start moved later this cycle (``TriggerParams.reanchor_tol``)
    reanchored_s: float = 0.0


def _vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


def _chunk(x, name: str = "policy_chunk") -> np.ndarray:
    c = np.asarray(x, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != D_A or c.shape[0] < 1 or not np.all(np.isfinite(c)):
        raise ValueError(f"{name} must be a finite (T_p, {D_A}) array, got shape {c.shape}")
    return c


def needs_planning(
    scene: Scene, p_ee: np.ndarray, goal: np.ndarray, d_th: float, push_max: float = EgoParams.goal_push_max
) -> tuple[bool, str, float, bool]:
    """The paper's trigger test: (plan?, reason, d_t, line of sight free).

    ``push_max`` is how far a goal inside an obstacle's reach may be pushed out for the test; the
    planner pushes its goal by the same bound (``EgoParams.goal_push_max``)."""
    p = _vec3(p_ee, "p_ee")
    g = _vec3(goal, "goal")
    d = float(np.linalg.norm(g - p))
    target = g
    if len(scene) and float(scene.signed_distance(g)) < scene.params.r_ee:
        # a goal that touches an obstacle (a grasp beside it) has no free line of sight at all:
        # test the line to the nearest point clear of it; the policy covers the last centimetres
        pushed = push_out(scene, g, scene.params.r_ee + 0.005, push_max)
        target = g if pushed is None else pushed
    los_free = scene.line_of_sight(p, target)
    if not los_free:
        return True, "los_blocked", d, False
    if d > d_th:
        return True, "far_goal", d, True
    return False, "near_goal", d, True


def build_planned_chunk(
    plan_result: PlanResult,
    t_rel: float,
    policy_chunk: np.ndarray,
    dt: float = DEFAULT_TIMING.dt,
    lead_steps: int = 0,
) -> np.ndarray:
    """T_p x 10 chunk: positions from the plan at plan-relative times t_rel + (k + lead_steps) dt
    (held at the goal after the plan ends), rot6d and gripper from ``policy_chunk``."""
    pc = _chunk(policy_chunk)
    if plan_result.spline is None:
        raise ValueError("plan_result has no trajectory")
    t = float(t_rel) + (np.arange(pc.shape[0]) + lead_steps) * dt
    out = pc.copy()
    out[:, :3] = plan_result.position_at(t)
    return out


class GoalTrigger:
    """Receding-horizon switch between the policy and the goal-directed planner.

    ``planner`` defaults to :func:`services.planner.ego.plan`; it is injectable so callers can
    change parameters (it must accept the same arguments).
    """

    def __init__(
        self,
        params: TriggerParams | None = None,
        limits: Limits | None = None,
        ego_params: EgoParams | None = None,
        planner: Callable[..., PlanResult] | None = None,
    ) -> None:
        self.params = params or TriggerParams()
        self.limits = limits or Limits()
        self.ego_params = ego_params or EgoParams()
        self._planner = planner or plan
        self.plan: PlanResult | None = None
        self.plan_t0: float = 0.0
        self.plan_goal: np.ndarray | None = None
        self.plan_grip: float | None = None  # the gripper command held while plans drive
        #: the last goal a plan was found for, and since when it stands in for a blocked ĝ
        self.reach_goal: np.ndarray | None = None
        self.hold_since: float | None = None

    def _drop_plan(self) -> None:
        self.plan = None
        self.plan_goal = None
        self.plan_t0 = 0.0
        self.plan_grip = None

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self._drop_plan()
        self.reach_goal = None
        self.hold_since = None

    def _goal_blocked(self, g: np.ndarray, scene: Scene) -> bool:
        """Whether the planner would refuse ĝ as ``goal_blocked`` (no free point within the goal
        push of its approach point); the lattice search runs only for a goal inside the clearance."""
        g_plan = np.clip(g + np.array([0.0, 0.0, self.params.approach_height]), scene.lo, scene.hi)
        thr = scene.params.clearance
        if not len(scene) or float(scene.signed_distance(g_plan)) >= thr:
            return False
        return push_out(scene, g_plan, thr + GOAL_PUSH_MARGIN, self.ego_params.goal_push_max) is None

    def _held_goal(self, t: float, p: np.ndarray, g: np.ndarray, scene: Scene) -> np.ndarray | None:
        """The goal that stands in for ĝ this cycle, or None. The hold ends when ĝ is no longer
        blocked, and for good (the goal is forgotten) once the hand is within d_th of the held
        goal or ``hold_goal_s`` has passed."""
        if self.hold_since is None or self.reach_goal is None:
            return None
        if (
            t - self.hold_since > self.params.hold_goal_s
            or float(np.linalg.norm(self.reach_goal - p)) < self.params.d_th
        ):
            self.hold_since = None
            self.reach_goal = None
            return None
        if not self._goal_blocked(g, scene):
            self.hold_since = None
            return None
        return self.reach_goal

    def _chunk_from_plan(self, plan: PlanResult, t_rel: float, pc: np.ndarray) -> np.ndarray:
        chunk = build_planned_chunk(plan, t_rel, pc, self.params.dt, self.params.lead_steps)
        if self.params.hold_gripper:
            if self.plan_grip is None:
                self.plan_grip = float(pc[0, 9])
            chunk[:, 9] = self.plan_grip
        return chunk

    def _kept_plan_collides(self, scene: Scene, t_plan: float) -> bool:
        assert self.plan is not None and self.plan.spline is not None
        sp = self.plan.spline
        t0 = min(max(t_plan, 0.0), sp.duration)
        n = max(2, int(np.ceil((sp.duration - t0) * self.limits.v_max / self.params.check_step)) + 1)
        x = sp.evaluate(np.linspace(t0, sp.duration, n))
        if len(scene) == 0:
            return False
        return bool(np.any(scene.signed_distance(x) < scene.params.clearance - 1e-6))

    def _reanchor(self, tp: float, p: np.ndarray) -> float:
        """The kept plan's time for the hand at ``p`` (see ``TriggerParams.reanchor_tol``):
        ``tp``, or the earlier time nearest to ``p``, the plan's start moved by the difference."""
        assert self.plan is not None and self.plan.spline is not None
        prm, sp = self.params, self.plan.spline
        if prm.reanchor_tol <= 0:
            return tp
        tc = min(max(tp, 0.0), sp.duration)
        if float(np.linalg.norm(sp.evaluate(np.array([tc]))[0] - p)) <= prm.reanchor_tol:
            return tp
        ts = np.arange(min(tc, tp - prm.dt), tp - prm.reanchor_window_s - 1e-9, -prm.dt / 4.0)
        ts = ts[ts >= 0.0]
        if ts.size == 0:
            return tp
        d = np.linalg.norm(sp.evaluate(ts) - p, axis=1)
        k = int(np.argmin(d))
        if d[k] > prm.reanchor_tol:
            return tp
        self.plan_t0 += tp - float(ts[k])
        return float(ts[k])

    def _kept_plan_cause(self, tp: float, goal: np.ndarray, scene: Scene, expired: bool) -> str:
        """Why the kept plan can no longer drive at plan time ``tp`` ("goal_moved",
        "plan_expired", "plan_collides"), or "" when it still can."""
        assert self.plan is not None and self.plan_goal is not None
        if float(np.linalg.norm(goal - self.plan_goal)) > self.params.replan_goal_tol:
            return "goal_moved"
        if expired:
            return "plan_expired"
        if self._kept_plan_collides(scene, tp):
            return "plan_collides"
        return ""

    def step(
        self,
        t: float,
        p_ee: np.ndarray,
        goal: np.ndarray,
        scene: Scene,
        policy_chunk: np.ndarray,
        v_ee: np.ndarray | None = None,
        a_ee: np.ndarray | None = None,
        plan_wall_s: float | None = None,
    ) -> TriggerOutput:
        """One inference cycle; see the module docstring for the transitions. ``plan_wall_s``:
        a wall-clock budget for this cycle's plans (``EgoParams.max_plan_wall_s``); a plan over
        it fails as ``work_cap`` and the policy chunk passes through flagged."""
        prm = self.params
        ego = self.ego_params
        if plan_wall_s is not None:
            ego = dataclasses.replace(ego, max_plan_wall_s=max(float(plan_wall_s), 1e-6))
        pc = _chunk(policy_chunk)
        p = _vec3(p_ee, "p_ee")
        g = _vec3(goal, "goal")
        if not np.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        held = self._held_goal(t, p, g, scene)
        if held is not None:
            g = held
        out = self._step(t, p, g, scene, pc, v_ee, a_ee, ego)
        if held is None and out.flagged and out.plan_reason == "goal_blocked" and prm.hold_goal_s > 0:
            if self.reach_goal is not None and float(np.linalg.norm(self.reach_goal - p)) >= prm.d_th:
                self.hold_since = float(t)
                held = self.reach_goal
                out = self._step(t, p, held, scene, pc, v_ee, a_ee, ego)
        if held is not None:
            out.goal_held = True
            if out.flagged:  # no plan to the held goal either: forget it
                self.hold_since = None
                self.reach_goal = None
        elif out.source == "planner" and out.replanned:
            self.reach_goal = g.copy()
        return out

    def _step(self, t, p, g, scene, pc, v_ee, a_ee, ego: EgoParams) -> TriggerOutput:
        """:meth:`step` toward the goal ``g`` (ĝ_t or the held goal), planning with ``ego``."""
        prm = self.params
        do_plan, reason, d, los = needs_planning(scene, p, g, prm.d_th, self.ego_params.goal_push_max)
        if not do_plan and prm.finish_plan and self.plan is not None:
            tp = t - self.plan_t0
            if not self._kept_plan_cause(tp, g, scene, expired=tp >= self.plan.duration):
                return TriggerOutput(
                    "planner",
                    "finish_plan",
                    self._chunk_from_plan(self.plan, tp, pc),
                    d_goal=d,
                    los_free=los,
                    plan=self.plan,
                )
        if not do_plan:
            self._drop_plan()
            return TriggerOutput("policy", reason, pc.copy(), d_goal=d, los_free=los)

        cause = "new"
        shift = 0.0
        if self.plan is not None and self.plan_goal is not None:
            tp = t - self.plan_t0
            if self.plan.spline is not None:
                tp_a = self._reanchor(tp, p)
                shift, tp = tp - tp_a, tp_a
            cause = self._kept_plan_cause(tp, g, scene, expired=tp > self.plan.duration + prm.dt)
            if not cause:
                chunk = self._chunk_from_plan(self.plan, tp, pc)
                return TriggerOutput(
                    "planner", "keep_plan", chunk, d_goal=d, los_free=los, plan=self.plan, reanchored_s=shift
                )
            # Start the new plan from the kept plan's state when we were following it (continuity).
            if v_ee is None and cause != "plan_expired":
                tp_c = min(max(tp, 0.0), self.plan.duration)
                v_ee = self.plan.velocity_at(tp_c)
                a_ee = self.plan.acceleration_at(tp_c)
        g_plan = np.clip(g + np.array([0.0, 0.0, prm.approach_height]), scene.lo, scene.hi)
        res = self._planner(p, g_plan, scene, start_v=v_ee, start_a=a_ee, limits=self.limits, params=ego)
        if not res.success:
            self._drop_plan()
            return TriggerOutput(
                "policy",
                "plan_failed",
                pc.copy(),
                flagged=True,
                replanned=True,
                replan_cause=cause,
                plan_reason=res.reason,
                d_goal=d,
                los_free=los,
                plan=res,
            )
        self.plan = res
        self.plan_t0 = float(t)
        self.plan_goal = g.copy()
        chunk = self._chunk_from_plan(res, 0.0, pc)
        return TriggerOutput(
            "planner", reason, chunk, replanned=True, replan_cause=cause, d_goal=d, los_free=los, plan=res
        )
