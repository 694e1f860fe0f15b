"""Refiner service: ``chunk/planned`` -> MINCO refinement -> ``chunk/exec``.

The splice step is the request's announced ``effect_step`` (stepped clock), else predicted
from the newest ``exec/state``: the chunk can take effect at the step after the one the executor
is in (never before the chunk's own observation step). The
refinement starts from the committed plan's position, velocity and acceleration at that step, so
consecutive chunks join C²; the executor starts the trajectory no earlier than its ``t0``.
A chunk that cannot be refined passes through as its keypoints, flagged and counted.

Bounded work: every refinement is capped in pieces and evaluations
(:class:`~services.refiner.optimize.RefineParams`); a chunk beyond the piece cap passes through
flagged, a solve cut short by the evaluation cap keeps its best point; both count
``work_cap_<cap>`` (docs/ARCHITECTURE.md, "Work caps").
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from typing import Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.messages import ExecChunk, ExecState, PlannedChunk, TrajectoryMsg
from common.service import Service, ServiceContext, run_service, service_argparser
from common.transport import ChunkOrder, Counters, StampOrder
from common.trajectory import Trajectory
from services.refiner.optimize import RefineParams, WorkCapExceeded, refine

log = logging.getLogger("lago.refiner")

_REFINE = RefineParams()  # the algorithm's defaults, which RefinerParams exposes by name


class RefinerParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: minco: refine; bypass: pass the keypoints through as a piecewise-linear trajectory
    mode: Literal["minco", "bypass"] = "minco"
    #: keypoints refined from the splice step on (the rest of the chunk is dropped). The default
    #: keeps the whole chunk: the next request's future-action condition A^c (T_f steps, shifted
    #: by up to delta_max) is read from this plan, and 12 keypoints left only ~5 steps beyond the
    #: next request, so conditions shifted by 3 or more were silently absent
    keypoints: int = Field(16, ge=2, le=64)
    #: the refinement's time mode, time weight and waypoint weight: :class:`RefineParams`'s
    #: fields of the same name, whose defaults (and reasons) they take
    time_mode: Literal["free", "fixed_total", "fixed"] = _REFINE.time_mode
    lambda_time: float = Field(_REFINE.lambda_time, ge=0)
    waypoint_weight: float | None = Field(_REFINE.waypoint_weight, gt=0)
    #: the share of ``limits.a_max`` the refined trajectory leaves unused on the realtime clock
    #: (chunks that carry a time budget), so that the executor, which holds a_max, can still
    #: close a tracking error while the plan accelerates (a late splice, a preempted tick): it
    #: halved the realtime ticks on the acceleration bound (reports/reliability.md)
    acc_headroom: float = Field(0.2, ge=0, lt=0.5)
    #: the same on the stepped clock, where nothing disturbs the tracking: there 0.2 only slowed
    #: the plans (ISJ 2.62e4 against 2.17e4), and the studies were measured at 0
    acc_headroom_stepped: float = Field(0.0, ge=0, lt=0.5)


def refine_params(config, p: RefinerParams, realtime: bool = False):
    """The MINCO parameters (``services.refiner.optimize.RefineParams``) from the stack config and
    the service's params, for chunks on the realtime clock or the stepped one (their
    acceleration headroom differs; the service and ``lago bench refiner`` both call this)."""
    lim = config.limits
    headroom = p.acc_headroom if realtime else p.acc_headroom_stepped
    return RefineParams(
        dt=config.timing.dt,
        pos_lo=tuple(lim.workspace_lo),
        pos_hi=tuple(lim.workspace_hi),
        vel_max=lim.v_max,
        acc_max=lim.a_max * (1.0 - headroom),
        time_mode=p.time_mode,
        lambda_time=p.lambda_time,
        waypoint_weight=p.waypoint_weight,
    )


class RefinerService(Service):
    """MINCO spatial-temporal refinement of every executed chunk."""

    name = "refiner"

    def __init__(self, config, params=None):
        super().__init__(config, params)
        args = self.params.pop("_args", None)
        if args is not None and getattr(args, "mode", None):
            self.params["mode"] = args.mode
        self.p = RefinerParams(**self.params)
        self.refine_params = refine_params(config, self.p)  # the stepped clock's
        self.refine_params_realtime = refine_params(config, self.p, realtime=True)
        self.splice_lead = config.timing.splice_lead
        # stale, duplicate and out-of-order messages never reach the loop (see the planner)
        self.state_order = StampOrder(on_accept=self._on_state)
        self.chunk_order = ChunkOrder(config.timing.T_p - 1, state=lambda: self.state_order.newest)
        #: work-cap refusals; ``run`` replaces it with the service's counters (telemetry)
        self.counters = Counters()

    def _on_state(self, prev: ExecState | None, msg: ExecState) -> None:
        if prev is not None and (msg.episode, msg.step) < (prev.episode, prev.step):
            self.chunk_order.reset()  # a newer executor process: its request ids begin again

    def process(self, chunk: PlannedChunk, state: ExecState | None) -> tuple[ExecChunk, str]:
        """Refine one chunk; returns the message and an outcome tag for the counters (work
        caps count ``work_cap_<cap>`` in ``self.counters``)."""
        t0 = time.perf_counter()
        acts = np.asarray(chunk.actions, dtype=np.float64)
        base = {
            k: getattr(chunk, k)
            for k in PlannedChunk.model_fields
            if k not in ("schema_version", "robot_id", "seq", "stamp_ns")
        }
        if self.p.mode == "bypass":
            traj = Trajectory.from_keypoints(float(chunk.obs_step), acts, "linear")
            return self._msg(base, traj, chunk.actions, t0, False), "bypass"
        if state is not None and state.episode != chunk.episode:
            state = None  # the previous episode's plan and pose say nothing about this one
        splice = chunk.splice_step(state, self.splice_lead)
        i0 = splice - chunk.obs_step
        kp = acts[i0 : i0 + self.p.keypoints]
        if len(kp) < 2:
            return self._msg(base, None, chunk.actions, t0, True), "too_late"
        try:
            start = chunk.start_pva(state, splice, kp[0], self.config.timing.dt)
            prm = self.refine_params if chunk.budget_ms is None else self.refine_params_realtime
            traj, res = refine(kp, start, prm, t0=float(splice))
            if res.work_cap:
                self.counters.inc(f"work_cap_{res.work_cap}")
            if not res.success:
                raise ValueError(res.reason or "optimizer failed")
        except WorkCapExceeded as exc:
            self.counters.inc(f"work_cap_{exc.cap}")
            log.warning("chunk %d not refined: %s", chunk.request_id, exc)
            return self._msg(base, None, chunk.actions, t0, True), "work_cap"
        except ValueError as exc:
            log.warning("chunk %d not refined: %s", chunk.request_id, exc)
            return self._msg(base, None, chunk.actions, t0, True), "failed"
        samples = traj.sample_steps().astype(np.float32)
        try:
            return self._msg(base, traj, samples, t0, False), "ok" if res.bounds_ok else "bounds_violated"
        except ValueError as exc:
            # an overshooting solution (e.g. a rot6d component beyond the wire bound) must cost this
            # chunk's refinement, not the service: pass the keypoints through, flagged
            log.warning("chunk %d: refined trajectory not sendable: %s", chunk.request_id, str(exc).splitlines()[-1])
            return self._msg(base, None, chunk.actions, t0, True), "unsendable"

    @staticmethod
    def _msg(base: dict, traj: Trajectory | None, samples: np.ndarray, t0: float, failed: bool) -> ExecChunk:
        tm = None if traj is None else TrajectoryMsg.from_trajectory(traj)
        return ExecChunk(
            **base,
            trajectory=tm,
            samples=np.asarray(samples, np.float32),
            refine_ms=(time.perf_counter() - t0) * 1e3,
            refine_failed=failed,
        )

    async def run(self, ctx: ServiceContext) -> None:
        chunks = ctx.transport.subscribe_async(PlannedChunk, maxsize=16, accept=self.chunk_order)
        states = ctx.transport.subscribe_async(ExecState, accept=self.state_order)
        pub = ctx.transport.publisher(ExecChunk, block=True)  # a lost chunk costs a whole request cycle
        self.counters = ctx.counters
        state: ExecState | None = None
        while not ctx.stopping.is_set():
            chunk = await chunks.get(timeout=0.5)
            newest = states.get_nowait()
            if newest is not None:
                state = newest
            if chunk is None:
                continue
            # process() ignores a state of another episode; ``state`` itself is kept: a late
            # chunk of the last episode must not drop the new episode's state, which may be the
            # only one before its first chunk arrives (that chunk then started off the hold)
            try:
                # off the event loop (as the planner does): telemetry and liveliness keep their
                # rate while a chunk is refined, and a burst of slow chunks cannot starve them
                msg, outcome = await asyncio.to_thread(self.process, chunk, state)
            except Exception:  # one message must never take the service down
                ctx.counters.inc("process_errors")
                log.exception("chunk %d dropped: processing raised", chunk.request_id)
                continue
            ctx.counters.inc(f"refine_{outcome}")
            if msg.refine_failed:
                ctx.counters.inc("refine_failures")
            ctx.latency.add("refine", msg.refine_ms)
            pub.put(msg)


def main(argv: Sequence[str] | None = None) -> int:
    p: argparse.ArgumentParser = service_argparser("refiner", RefinerService.__doc__ or "")
    p.add_argument("--mode", choices=["minco", "bypass"], help="override services.refiner.params.mode")
    return run_service(RefinerService, argv, parser=p)
