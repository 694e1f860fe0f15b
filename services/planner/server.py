"""Planner service: ``chunk/policy`` (+ ``exec/state``, ``scene``) -> ``chunk/planned``.

Modes (``services.planner.params.mode``): ``none`` passes the policy chunk through; ``local`` is
the paper's Local baseline (project colliding actions, short A* detours); ``goal`` is LAGO's
goal-directed planning (trigger on a blocked line of sight or a far goal, EGO-style B-spline).

Timing: a chunk answers observation step t but can only take effect after the executor's current
step, so planning starts from the committed plan's state at the *splice step* (the request's
announced ``effect_step`` on the stepped clock, else the step after the newest ``exec/state``). Actions before the splice step are in the past and kept as the policy
made them (the executor drops them). Planning failures pass the policy chunk through, flagged.

Bounded work: a scene beyond a work cap of :class:`~services.planner.collision.SceneParams` is
refused (the previous scene stays; one that is only beyond it with its arm parts is taken without
them), a chunk whose planning or filtering would exceed one passes
through flagged; both are counted as ``work_cap_<cap>`` (docs/ARCHITECTURE.md, "Work caps").
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import time
from typing import Literal, NamedTuple, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.messages import ACTION_DIM, ExecState, PlannedChunk, PolicyChunk, Scene as SceneMsg
from common.service import Service, ServiceContext, run_service, service_argparser
from common.transport import ChunkOrder, Counters, StampOrder
from services.planner.collision import Scene, SceneParams, WorkCapExceeded
from services.planner.ego import EgoParams, Limits
from services.planner.local_filter import StallGuard, TurningHand, hold_chunk, local_filter
from services.planner.trigger import GoalTrigger, TriggerParams

log = logging.getLogger("lago.planner")

# the algorithms' defaults, which PlannerParams exposes by name
_SCENE, _TRIGGER, _EGO = SceneParams(), TriggerParams(), EgoParams()


class PlannerParams(BaseModel):
    """``services.planner.params``. The geometry, trigger and EGO keys are the fields of the same
    name of :class:`SceneParams`, :class:`TriggerParams` and :class:`EgoParams`, whose defaults
    (and reasons) they take."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["none", "local", "goal"] = "goal"
    r_ee: float = Field(_SCENE.r_ee, gt=0)
    s_m: float = Field(_SCENE.s_m, ge=0)
    resolution: float = Field(_SCENE.resolution, gt=0)
    d_th: float = Field(_TRIGGER.d_th, gt=0)
    replan_goal_tol: float = Field(_TRIGGER.replan_goal_tol, ge=0)
    approach_height: float = Field(_TRIGGER.approach_height, ge=0)
    finish_plan: bool = _TRIGGER.finish_plan
    hold_goal_s: float = Field(_TRIGGER.hold_goal_s, ge=0)
    reanchor_tol: float = Field(_TRIGGER.reanchor_tol, ge=0)
    #: a goal inside the clearance is moved to the nearest free point at most this far (m);
    #: farther: the goal is blocked (``EgoParams.goal_push_max``)
    goal_push_max: float = Field(_EGO.goal_push_max, ge=0)
    #: goal mode: chunks the policy drives (near the goal, or where planning failed) still pass
    #: the local filter with this clearance (about the palm's half-width, no margin, so a grasp
    #: beside an obstacle stays possible); None: the paper's goal mode, policy chunks unchecked
    policy_filter_clearance: float | None = Field(0.08, gt=0)
    #: the margin the local filter keeps each arm part (palm and fingers included) beyond its
    #: radius, where the hand sphere keeps none: the filter checks the actions and straight
    #: segments between them, and the refined path and the arm's shape drift from both. At 2 cm
    #: it reshaped six times as many chunks and success fell (reports/planner.md), hence 0
    policy_filter_arm_margin: float = Field(0.0, ge=0)
    #: the local filter also checks the arm parts that turn with the hand (``ArmPart.rigid``) at
    #: each action's own orientation, not only in the pose the scene was measured in (the hand
    #: turns 15-45 degrees within a scene interval before many contacts): contact onsets 16 -> 13
    #: and 10 -> 2 on two 50-episode seed sets, success unchanged (reports/planner.md)
    policy_filter_turn_hand: bool = True
    #: after this many chunks in a row that the filter reshaped while the goal was blocked
    #: (``plan_failed: goal_blocked``), hold the hand where it is instead, until the policy
    #: sends a chunk that is not so (0: never). Such runs are the policy pushing toward a point
    #: inside an obstacle's clearance; the reshaped chunks ran along the obstacle and made the
    #: contacts; no pick_place or cup_transfer success had more than 2 in a row, and on
    #: box_organizing it cost one of 4 successes for 26 -> 8 onsets (reports/planner.md)
    policy_filter_stall_chunks: int = Field(3, ge=0)
    #: realtime clock: of a chunk's time budget (the request's ``budget_ms``: by when the answer
    #: must reach the executor, the next cycle's time already left out by the executor), what
    #: planning may use is what inference left less this reserve, and at least ``min_plan_ms``.
    #: The reserve covers this chunk's local filter, refining and transport (p99 under load
    #: 143-254 ms, 287 ms in one starving answer; reports/reliability.md) and a plan's overrun
    #: of its cap (up to ~50 ms: the cap is checked between iterations). A plan over it fails
    #: as ``work_cap plan_wall``; the policy chunk then passes the local filter. The stepped
    #: clock sends no budget: the world waits, and a run does not depend on the machine's load
    budget_reserve_ms: float = Field(350.0, ge=0)
    min_plan_ms: float = Field(30.0, gt=0)


class PlannerAlgoParams(NamedTuple):
    """The algorithm parameters the planner service runs with (see :func:`algorithm_params`)."""

    scene: SceneParams
    limits: Limits
    trigger: TriggerParams
    ego: EgoParams


def algorithm_params(config, p: PlannerParams) -> PlannerAlgoParams:
    """Collision scene, limits, trigger and EGO parameters from the stack config and the service's
    params (the service and ``lago bench planner`` both call this)."""
    scene = SceneParams(
        r_ee=p.r_ee,
        s_m=p.s_m,
        resolution=p.resolution,
        lo=tuple(config.limits.workspace_lo),
        hi=tuple(config.limits.workspace_hi),
    )
    limits = Limits(v_max=config.limits.v_max, a_max=config.limits.a_max)
    trigger = TriggerParams(
        d_th=p.d_th,
        replan_goal_tol=p.replan_goal_tol,
        dt=config.timing.dt,
        approach_height=p.approach_height,
        finish_plan=p.finish_plan,
        hold_goal_s=p.hold_goal_s,
        reanchor_tol=p.reanchor_tol,
    )
    return PlannerAlgoParams(scene, limits, trigger, EgoParams(goal_push_max=p.goal_push_max))


def splice_state(
    chunk: PolicyChunk, state: ExecState | None, step: int, dt: float, fallback: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose (D_a,), velocity (m/s) and acceleration (m/s²) of the position where the chunk takes
    effect (:meth:`PolicyChunk.start_pva`: announced by the request, else from ``exec/state``,
    else at rest at ``fallback``, the chunk's own action there)."""
    pva = chunk.start_pva(state, step, np.asarray(fallback, dtype=np.float64), dt)
    return pva[0], pva[1, :3] / dt, pva[2, :3] / dt**2


class PlannerService(Service):
    """Line-of-sight check and goal-directed planning around obstacles."""

    name = "planner"

    def __init__(self, config, params=None):
        super().__init__(config, params)
        args = self.params.pop("_args", None)
        if args is not None and getattr(args, "mode", None):
            self.params["mode"] = args.mode
        self.p = PlannerParams(**self.params)
        self.dt = config.timing.dt
        self.splice_lead = config.timing.splice_lead
        algo = algorithm_params(config, self.p)
        self.scene_params = algo.scene
        self.limits = algo.limits
        self.trigger = GoalTrigger(algo.trigger, limits=self.limits, ego_params=algo.ego)
        self.scene = self._build_scene(None)
        self.filter_scene = self._build_filter_scene(None)
        self.filter_hand: TurningHand | None = None
        self.stall = StallGuard(self.p.policy_filter_stall_chunks)
        self.scene_id: int | None = None
        self.episode: int | None = None
        # stale, duplicate and out-of-order messages are dropped before they reach the loop: a
        # replayed chunk would otherwise move the trigger's state, an old state the splice step
        self.state_order = StampOrder(on_accept=self._on_state)
        self.chunk_order = ChunkOrder(config.timing.T_p - 1, state=lambda: self.state_order.newest)
        self.scene_order = StampOrder()
        #: refusals by reason; ``run`` replaces it with the service's counters (telemetry)
        self.counters = Counters()

    def _on_state(self, prev: ExecState | None, msg: ExecState) -> None:
        if prev is not None and (msg.episode, msg.step) < (prev.episode, prev.step):
            self.chunk_order.reset()  # a newer executor process: its request ids begin again

    def _build_scene(self, msg: SceneMsg | None):
        params = self.scene_params
        if msg is not None:
            params = dataclasses.replace(params, lo=tuple(msg.workspace_lo), hi=tuple(msg.workspace_hi))
        return _scene(msg, params)

    def _build_filter_scene(self, msg: SceneMsg | None):
        if self.p.mode != "goal" or self.p.policy_filter_clearance is None:
            return None
        lo, hi = (
            (msg.workspace_lo, msg.workspace_hi) if msg is not None else (self.scene_params.lo, self.scene_params.hi)
        )
        params = dataclasses.replace(
            self.scene_params,
            r_ee=self.p.policy_filter_clearance,
            s_m=0.0,
            arm_margin=self.p.policy_filter_arm_margin,
            lo=tuple(lo),
            hi=tuple(hi),
        )
        return _scene(msg, params)

    def _build_filter_hand(self, filter_scene: Scene | None, msg: SceneMsg) -> TurningHand | None:
        if filter_scene is None or not self.p.policy_filter_turn_hand:
            return None
        return TurningHand.build(filter_scene, msg.arm, msg.tcp_rot6d)

    def set_scene(self, msg: SceneMsg) -> None:
        """Build the scene (and the policy filter's); raises ValueError (WorkCapExceeded for a
        scene beyond a work cap) and keeps the current scenes if either cannot be built.

        A scene whose arm parts take it past a work cap is taken without them (counted as
        ``scene_arm_dropped`` and ``work_cap_<cap>``): the arm multiplies the obstacles, and
        keeping the hand clear of the new obstacles beats keeping the whole arm clear of old
        ones, or of none at the first scene."""
        if msg.scene_id == self.scene_id:
            return
        try:
            scene = self._build_scene(msg)
            filter_scene = self._build_filter_scene(msg)
            hand = self._build_filter_hand(filter_scene, msg)
        except WorkCapExceeded as exc:
            if not msg.arm:
                raise
            self.counters.inc("scene_arm_dropped")
            self.counters.inc(f"work_cap_{exc.cap}")
            log.warning("scene %d: arm parts dropped, beyond a work cap: %s", msg.scene_id, exc)
            bare = msg.model_copy(update={"arm": []})
            scene = self._build_scene(bare)
            filter_scene = self._build_filter_scene(bare)
            hand = None
        self.scene, self.filter_scene, self.filter_hand, self.scene_id = scene, filter_scene, hand, msg.scene_id

    def receive_scene(self, msg: SceneMsg) -> bool:
        """:meth:`set_scene`, counting a refusal (``rejected_scenes``, and ``work_cap_<cap>``
        for a scene beyond a work cap) instead of raising; whether the scene was taken."""
        try:
            self.set_scene(msg)
        except WorkCapExceeded as exc:
            self.counters.inc("rejected_scenes")
            self.counters.inc(f"work_cap_{exc.cap}")
            log.warning("scene %d refused: %s", msg.scene_id, exc)
            return False
        except ValueError as exc:
            self.counters.inc("rejected_scenes")
            log.warning("scene %d rejected: %s", msg.scene_id, exc)
            return False
        return True

    def plan_budget_s(self, chunk: PolicyChunk, spent_s: float = 0.0) -> float | None:
        """The wall-clock budget (s) of this chunk's plans: None without a time budget (the
        stepped clock), else what the request's budget leaves after inference, the time
        already spent here and ``budget_reserve_ms``, at least ``min_plan_ms``."""
        if chunk.budget_ms is None:
            return None
        left = chunk.budget_ms - chunk.inference_ms - spent_s * 1e3 - self.p.budget_reserve_ms
        return max(left, self.p.min_plan_ms) / 1e3

    def process(self, chunk: PolicyChunk, state: ExecState | None) -> tuple[PlannedChunk, bool]:
        """Plan one chunk; returns the message and whether planning failed.

        Work beyond a cap (``work_cap``: the plan's, or the local filter's WorkCapExceeded)
        passes the chunk through flagged and counts ``work_cap_<cap>``."""
        t0 = time.perf_counter()
        if chunk.episode != self.episode:
            self.trigger.reset()
            self.stall.reset()
            self.episode = chunk.episode
        base = {
            k: getattr(chunk, k)
            for k in PolicyChunk.model_fields
            if k not in ("schema_version", "robot_id", "seq", "stamp_ns")
        }
        acts = np.asarray(chunk.actions, dtype=np.float64)
        if state is not None and state.episode != chunk.episode:
            state = None
        splice = chunk.splice_step(state, self.splice_lead)
        i0 = min(splice - chunk.obs_step, len(acts) - 1)
        # an empty chunk (well formed, but nothing to plan) falls through to the flagged pass below
        here = acts[i0] if len(acts) else np.zeros(ACTION_DIM)
        pose_s, v_s, a_s = splice_state(chunk, state, splice, self.dt, here)
        p_s = pose_s[:3]
        source, trigger, failed, out = "policy", self.p.mode, False, acts
        caps: set[str] = set()  # work caps this chunk hit, each counted once
        try:
            if self.p.mode == "local":
                res = local_filter(acts[i0:], p_s, self.scene)
                out = np.concatenate([acts[:i0], res.chunk])
                source = "local_filter" if res.changed else "policy"
                trigger = "collision" if res.n_colliding else "free"
                failed = bool(res.detour_failed) or not res.collision_free
            elif self.p.mode == "goal":
                # the trigger indexes chunks from the splice step: pad the tail to keep T_p rows
                ahead = np.concatenate([acts[i0:], np.repeat(acts[-1:], i0, axis=0)])
                res = self.trigger.step(
                    splice * self.dt,
                    p_s,
                    np.asarray(chunk.goal, np.float64),
                    self.scene,
                    ahead,
                    v_ee=v_s,
                    a_ee=a_s,
                    plan_wall_s=self.plan_budget_s(chunk, time.perf_counter() - t0),
                )
                out = np.concatenate([acts[:i0], res.chunk[: len(acts) - i0]])
                source, trigger, failed = res.source, res.reason, res.flagged
                if res.flagged and res.plan_reason:
                    trigger = f"{res.reason}: {res.plan_reason}"  # the episode log keeps why
                    if res.plan_reason == "work_cap" and res.plan is not None:
                        cap = res.plan.info.get("work_cap", "unknown")
                        caps.add(cap)
                        trigger = f"{trigger} {cap}"
                if res.goal_held:
                    trigger = f"{trigger} (held goal)"
                if res.reanchored_s > 0:
                    self.counters.inc("plan_reanchored")
                stalled = False
                if res.source == "policy" and self.filter_scene is not None and len(self.filter_scene):
                    filt = local_filter(out[i0:], p_s, self.filter_scene, hand=self.filter_hand)
                    if filt.changed:
                        out = np.concatenate([acts[:i0], filt.chunk])
                        source = "local_filter"
                        stalled = res.plan_reason == "goal_blocked"
                if self.stall.step(stalled):
                    out = np.concatenate([acts[:i0], hold_chunk(out[i0:], p_s, pose_s)])
                    self.counters.inc("stall_hold")
                    trigger = f"{trigger} (stall hold)"
        except WorkCapExceeded as exc:  # e.g. segment checks from a position far outside the workspace
            caps.add(exc.cap)
            log.warning("chunk %d passed through: %s", chunk.request_id, exc)
            out, source, trigger, failed = acts, "policy", f"work_cap {exc.cap}", True
        except ValueError as exc:  # bad geometry from a scene or chunk: pass through, flagged
            log.warning("planning failed for chunk %d: %s", chunk.request_id, exc)
            out, source, trigger, failed = acts, "policy", "error", True
        for cap in sorted(caps):
            self.counters.inc(f"work_cap_{cap}")
        try:
            msg = PlannedChunk(
                **{**base, "actions": out.astype(np.float32)},
                source=source,
                trigger=trigger[:64],
                plan_ms=(time.perf_counter() - t0) * 1e3,
                plan_failed=failed,
            )
        except ValueError as exc:  # a plan the wire cannot carry (beyond its bounds): pass through, flagged
            log.warning("chunk %d: planned chunk not sendable: %s", chunk.request_id, str(exc).splitlines()[-1])
            failed = True
            msg = PlannedChunk(
                **{**base, "actions": acts.astype(np.float32)},
                source="policy",
                trigger="error",
                plan_ms=(time.perf_counter() - t0) * 1e3,
                plan_failed=True,
            )
        return msg, failed

    async def run(self, ctx: ServiceContext) -> None:
        chunks = ctx.transport.subscribe_async(PolicyChunk, maxsize=16, accept=self.chunk_order)
        states = ctx.transport.subscribe_async(ExecState, accept=self.state_order)
        scenes = ctx.transport.subscribe_async(SceneMsg, accept=self.scene_order)
        pub = ctx.transport.publisher(PlannedChunk, block=True)  # a lost chunk costs a whole request cycle
        self.counters = ctx.counters
        state: ExecState | None = None
        while not ctx.stopping.is_set():
            chunk = await chunks.get(timeout=0.5)
            newest = states.get_nowait()
            state = newest if newest is not None else state
            scene = scenes.get_nowait()
            if scene is not None and scene.scene_id != self.scene_id:
                # a new id rebuilds the grid (tens of ms, more with the arm): off the event loop;
                # a chunk that came with it waits for it, which its latency shows
                t_scene = time.perf_counter()
                await asyncio.to_thread(self.receive_scene, scene)
                ctx.latency.add("scene_build", (time.perf_counter() - t_scene) * 1e3)
            if chunk is None:
                continue
            try:
                msg, failed = await asyncio.to_thread(self.process, chunk, state)
            except Exception:  # one message must never take the service down
                ctx.counters.inc("process_errors")
                log.exception("chunk %d dropped: processing raised", chunk.request_id)
                continue
            ctx.counters.inc(f"source_{msg.source}")
            if failed:
                ctx.counters.inc("plan_failures")
            ctx.latency.add("plan", msg.plan_ms)
            pub.put(msg)


def _scene(msg: SceneMsg | None, params) -> Scene:
    """The collision model of a scene message: its obstacles, and the arm parts it names kept
    clear along with the hand sphere."""
    if msg is None:
        return Scene([], params)
    return Scene([o.as_dict() for o in msg.obstacles], params, arm=msg.arm)


def main(argv: Sequence[str] | None = None) -> int:
    p: argparse.ArgumentParser = service_argparser("planner", PlannerService.__doc__ or "")
    p.add_argument("--mode", choices=["none", "local", "goal"], help="override services.planner.params.mode")
    return run_service(PlannerService, argv, parser=p)
