"""robot_sim service: the MuJoCo arm and the executor as one process.

The control loop runs on its own thread (the executor owns time: realtime or stepped); it
publishes ``policy/request`` when the executor asks, ``exec/state`` at every action step,
``scene`` on change and at 1 Hz, and ``episode`` at start and end. Chunks from ``chunk/exec`` are
handed to the executor from the event loop. In stepped mode a request whose answer does not come
is published again every second (inference may have started late or restarted), and an episode
whose chunk never comes is aborted after ``chunk_timeout_s``.

A hardware driver reuses this shell: ``params.driver`` selects the ``Robot`` implementation.

Driver faults (docs/HARDWARE.md): when the executor latches one (a driver call raised, a
non-finite state, the watchdog), the episode ends ``aborted`` with the reason, after the
executor's controlled stop. On a simulated driver the next episode starts as usual. On a
non-simulated one the latch is written to ``fault_file`` and the service starts no episode (no
``reset``) until an operator clears it with a ``ClearFault`` message (``lago clear-fault``); the
file also marks a running episode, so a process that died mid-episode and was restarted stays
latched too. ``FaultStatus`` on ``fault`` says where the latch stands.

This module is the shell: parameters, the driver, the executor and the topics. The episode loop
and its recording are ``episodes.py``; the latch file is ``latch.py``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import threading
import time
from typing import Literal, Sequence

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from common.execution import Executor, ExecutorConfig, ExecutorState, Request
from common.keys import alive_key, alive_pattern, service_of_alive_key
from common.messages import (
    ClearFault,
    EpisodeEvent,
    ExecChunk,
    ExecState,
    FaultStatus,
    PolicyRequest,
    Scene,
    TrajectoryMsg,
)
from common.service import Service, ServiceContext, run_service, service_argparser
from common.transport import ChunkOrder
from services.robot_sim.episodes import EpisodeRunner
from services.robot_sim.latch import FaultLatch

log = logging.getLogger("lago.robot_sim")


class RobotSimParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: the Robot under the executor: "sim" (MuJoCo), "ideal" (kinematic ideal arm with command
    #: latency and tracking lag), "servo" (the ideal arm on its own servo thread, run like
    #: hardware), or "package.module:Class" for a hardware driver
    driver: str = "sim"
    driver_params: dict = Field(default_factory=dict)
    task: str = "pick_place"
    obstacles: bool = False
    n_obstacles: int = Field(1, ge=1, le=2)
    #: send the driver's arm parts with the scene, so the planner keeps the whole arm clear
    #: (off: its hand sphere only); a new scene id when a part moved this far relative to the TCP
    arm_model: bool = True
    arm_tolerance_m: float = Field(0.02, gt=0, le=0.5)
    images: bool = False
    #: with ``images``: the cameras to render and their square side in pixels (None: the
    #: driver's own defaults); ``lago eval`` sets them from an image checkpoint's config
    cameras: list[str] | None = Field(None, max_length=4)
    image_size: int | None = Field(None, ge=8, le=256)
    episodes: int = Field(1, ge=0)  # 0: run episodes until stopped
    seed: int = 0
    clock: Literal["realtime", "stepped"] = "realtime"
    delay: int = Field(0, ge=0, le=15)  # stepped: the chunk for step t takes effect at t + delay
    shift: int = Field(0, ge=0, le=8)  # forced A^c shift (experiments)
    #: realtime: the episode's first answer takes effect as if on time (the robot held still
    #: for it); false where the scene can change while the robot waits
    first_answer_waits: bool = ExecutorConfig.first_answer_waits
    chunk_timeout_s: float = Field(60.0, gt=0)
    #: services that must be alive before the first episode starts (liveliness)
    wait_for: list[str] = Field(default_factory=lambda: ["inference", "planner", "refiner"])
    wait_timeout_s: float = Field(300.0, gt=0)
    rt_priority: int = Field(10, ge=0, le=99)  # SCHED_FIFO for the control thread where permitted
    log_dir: str | None = None  # per-episode logs (JSON summary + npz arrays)
    record: str | None = None  # mp4 of camera ext0
    viewer: bool = False
    #: non-simulated drivers: the fault latch (and running-episode marker) persisted across
    #: restarts of this service; {robot_id} is replaced
    fault_file: str = "~/.lago/{robot_id}/fault.json"


def state_message(s: ExecutorState) -> ExecState:
    hist = list(s.delta_hist)[:64]
    return ExecState(
        episode=s.episode,
        step=s.step,
        ee_pos=np.asarray(s.ee_pos, np.float64),
        ee_vel=np.asarray(s.ee_vel, np.float64),
        ee_acc=np.asarray(s.ee_acc, np.float64),
        gripper=float(np.clip(s.gripper, 0.0, 1.0)),
        committed_start_step=s.committed_start_step,
        committed=np.asarray(s.committed, np.float32).reshape(-1, 10)[:64],
        committed_traj=None if s.committed_traj is None else TrajectoryMsg.from_trajectory(s.committed_traj),
        cmd_pos=np.asarray(s.cmd_pos, np.float64),
        cmd_vel=np.asarray(s.cmd_vel, np.float64),
        cmd_acc=np.asarray(s.cmd_acc, np.float64),
        active_chunk=s.active_chunk,
        delta_last=s.delta_last,
        t_d=s.t_d,
        delta_hist=hist,
        counters={k: int(v) for k, v in list(s.counters.items())[:64]},
        last_request_id=s.last_request_id,
    )


def request_message(r: Request) -> PolicyRequest:
    return PolicyRequest(
        request_id=r.request_id,
        episode=r.episode,
        obs_step=r.obs_step,
        obs=r.observations,
        images=dict(r.images),
        future_actions=r.future_actions,
        deadline_step=r.deadline_step,
        effect_step=r.effect_step,
        effect_pva=r.effect_pva,
        budget_ms=r.budget_ms,
    )


def make_robot(p: RobotSimParams):
    """The episode-capable Robot selected by ``p.driver`` (see docs/HARDWARE.md for the contract)."""
    kw = dict(seed=p.seed, obstacles=p.obstacles, images=p.images, n_obstacles=p.n_obstacles, **p.driver_params)
    if p.cameras is not None:  # passed only when set: a hardware driver may not take them
        kw["cameras"] = tuple(p.cameras)
    if p.image_size is not None:
        kw["image_size"] = p.image_size
    if p.driver == "sim":
        from services.robot_sim.sim import SimRobot

        return SimRobot(p.task, viewer=p.viewer, **kw)
    if p.driver == "ideal":
        from services.robot_sim.ideal_arm import IdealArm

        return IdealArm(p.task, **kw)
    if p.driver == "servo":
        from services.robot_sim.ideal_arm import ServoArm

        return ServoArm(p.task, **kw)
    import importlib

    mod, _, cls = p.driver.partition(":")
    if not cls:
        raise ValueError(f"driver {p.driver!r}: expected 'sim', 'ideal', 'servo' or 'package.module:Class'")
    return getattr(importlib.import_module(mod), cls)(p.task, **kw)


class RobotSimService(Service):
    """Simulated robot + executor (owns the step clock and δ)."""

    name = "robot_sim"

    def __init__(self, config, params=None):
        super().__init__(config, params)
        args = self.params.pop("_args", None)
        if args is not None:
            for k in ("task", "episodes", "seed", "clock", "delay", "shift", "record", "log_dir"):
                v = getattr(args, k, None)
                if v is not None:
                    self.params[k] = v
            if getattr(args, "obstacles", False):
                self.params["obstacles"] = True
            if getattr(args, "viewer", False):
                self.params["viewer"] = True
            if getattr(args, "driver", None):
                self.params["driver"] = args.driver
        self.p = RobotSimParams(**self.params)
        self.robot = make_robot(self.p)
        self.exec_cfg = ExecutorConfig.from_stack(
            config.timing,
            config.limits,
            config.watchdog,
            mode=self.p.clock,
            stepped_delay=self.p.delay,
            forced_shift=self.p.shift,
            first_answer_waits=self.p.first_answer_waits,
            rt_priority=self.p.rt_priority if self.p.clock == "realtime" else 0,
        )
        self.stop = threading.Event()
        latch = None
        if not self.robot.is_simulated:
            latch = FaultLatch(os.path.expanduser(self.p.fault_file.format(robot_id=config.robot_id)))
            if latch.restore() is not None:
                log.error(
                    "driver fault latched from before this process started: %s; no episode starts until "
                    "`lago clear-fault`",
                    latch.latched["reason"],
                )
        self.runner = EpisodeRunner(self.robot, self.p, config, self.exec_cfg, latch, self.stop)

    @property
    def results(self) -> list[dict]:
        return self.runner.results

    # ------------------------------------------------------------------ event loop
    async def _wait_for_services(self, ctx: ServiceContext) -> bool:
        deadline = time.monotonic() + self.p.wait_timeout_s
        want = set(self.p.wait_for)
        while want and not ctx.stopping.is_set():
            alive = set()
            for name in want:
                replies = await asyncio.to_thread(
                    lambda n=name: list(
                        ctx.transport.session.liveliness().get(alive_key(ctx.transport.robot_id, n), timeout=0.5)
                    )
                )
                if any(r.ok is not None for r in replies):
                    alive.add(name)
            want -= alive
            if not want:
                break
            if time.monotonic() > deadline:
                log.error("services %s not alive after %.0f s", sorted(want), self.p.wait_timeout_s)
                return False
            log.info("waiting for %s", ", ".join(sorted(want)))
            await asyncio.sleep(1.0)
        return not ctx.stopping.is_set()

    async def run(self, ctx: ServiceContext) -> None:
        # stepped runs must be reproducible: a dropped exec/state moves the planner's and the
        # refiner's splice step, so there requests and states wait for a congested route instead
        stepped = self.p.clock == "stepped"
        pubs = {
            # realtime: sent from a thread of its own, waiting for a congested route. The control
            # thread must not block, and with DROP, the chain's only hop that may lose a message,
            # an answer never came in 2 of ~350 busy-core episodes (reports/reliability.md)
            "request": ctx.transport.publisher(PolicyRequest, block=True, threaded=not stepped),
            "state": ctx.transport.publisher(ExecState, block=stepped),
            "scene": ctx.transport.publisher(Scene),
            # one-shot, at episode boundaries only: never dropped
            "episode": ctx.transport.publisher(EpisodeEvent, block=True),
            "fault": ctx.transport.publisher(FaultStatus, block=True),
        }
        self.clears = ctx.transport.subscribe_async(ClearFault, maxsize=4)
        last_req: dict = {}

        def on_request(r: Request) -> None:  # control thread
            try:
                msg = request_message(r)
            except ValueError as exc:
                # an observation the wire refuses (an object thrown out of the scene by an
                # unstable contact): no request; the episode ends as a failure at its next check
                ctx.counters.inc("bad_observations")
                log.error(
                    "episode %d step %d: observation not sendable, request dropped: %s",
                    r.episode,
                    r.obs_step,
                    str(exc).splitlines()[-1],
                )
                ex.abandon_pending()
                return
            last_req["msg"], last_req["t"] = msg, time.monotonic()
            pubs["request"].put(msg)

        ex = Executor(self.robot, self.exec_cfg, on_request=on_request)
        # copies, out-of-order chunks and answers to nothing yet asked (a later episode or request
        # id than the executor's own) are refused before the bounded FIFO, where a burst of them
        # could evict a fresh chunk. No lateness check here: the executor measures δ of late
        # chunks too. The executor's view never lags, so no slack for ids ahead
        chunks = ctx.transport.subscribe_async(
            ExecChunk, maxsize=32, accept=ChunkOrder(None, state=ex.stream_position, id_lead=0)
        )
        # A pipeline service that (re)appears has missed the request in flight, or its answer died
        # with the previous process: send that request again at once instead of waiting for its
        # deadline (1.5 s at the defaults). Inference is stateless, so the answer is the same.
        back = threading.Event()
        pipeline = set(self.p.wait_for)

        def on_alive(sample) -> None:  # Zenoh's thread: only set a flag
            try:
                if sample.kind == zenoh.SampleKind.PUT and service_of_alive_key(str(sample.key_expr))[1] in pipeline:
                    back.set()
            except ValueError:
                pass

        alive_sub = ctx.transport.session.liveliness().declare_subscriber(
            alive_pattern(ctx.transport.robot_id), on_alive
        )
        try:
            await self._serve(ctx, ex, pubs, chunks, last_req, back)
        finally:
            try:
                alive_sub.undeclare()
            except Exception:  # already gone with the session
                pass

    async def _serve(
        self, ctx: ServiceContext, ex: Executor, pubs: dict, chunks, last_req: dict, back: threading.Event
    ) -> None:
        if not await self._wait_for_services(ctx):
            return
        back.clear()
        runner = self.runner
        pub = {
            "state": lambda st: pubs["state"].put(state_message(st)),
            "scene": pubs["scene"].put,
            "episode": pubs["episode"].put,
            "fault": pubs["fault"].put,
        }
        control = asyncio.create_task(asyncio.to_thread(runner.control, ctx, ex, pub))
        try:
            while not control.done():
                clear = self.clears.get_nowait()
                if clear is not None:
                    if runner.latched is not None:
                        runner.clear_by = clear.operator
                        runner.clear_request.set()
                    else:
                        pubs["fault"].put(runner.fault_status())  # nothing latched: say so
                msg = await chunks.get(timeout=0.2)
                if msg is not None:
                    traj = None
                    if msg.trajectory is not None:
                        try:
                            traj = msg.trajectory.to_trajectory()
                        except ValueError as exc:
                            ctx.counters.inc("rejected_trajectories")
                            log.warning("chunk %d: bad trajectory: %s", msg.request_id, exc)
                    status = ex.submit_chunk(
                        msg.request_id,
                        msg.obs_step,
                        actions=msg.actions,
                        trajectory=traj,
                        goal=msg.goal,
                        meta={
                            "source": msg.source,
                            "trigger": msg.trigger,
                            "inference_ms": msg.inference_ms,
                            "plan_ms": msg.plan_ms,
                            "refine_ms": msg.refine_ms,
                        },
                    )
                    ctx.counters.inc(f"chunk_{status}")
                    ctx.latency.add("inference", msg.inference_ms)
                    ctx.latency.add("plan", msg.plan_ms)
                    ctx.latency.add("refine", msg.refine_ms)
                    if "t" in last_req and last_req["msg"].request_id == msg.request_id:
                        ctx.latency.add("request_to_chunk", (time.monotonic() - last_req["t"]) * 1e3)
                if back.is_set():
                    back.clear()
                    if "msg" in last_req and ex.state().in_flight == last_req["msg"].request_id:
                        last_req["t"] = time.monotonic()
                        pubs["request"].put(last_req["msg"])
                        ctx.counters.inc("requests_resent")
                # stepped mode: an unanswered request is sent again (inference may have restarted)
                if ex.waiting_for_chunk() and "t" in last_req and time.monotonic() - last_req["t"] > 1.0:
                    last_req["t"] = time.monotonic()
                    pubs["request"].put(last_req["msg"])
                    ctx.counters.inc("requests_resent")
                if ctx.stopping.is_set():
                    self.stop.set()
        finally:
            self.stop.set()
            await control

    def close(self) -> None:
        try:
            self.robot.close()  # already closed by the control thread when it ran
        except Exception as exc:  # closing must not turn a clean stop into a crash
            log.warning("closing the robot: %s", exc)


def main(argv: Sequence[str] | None = None) -> int:
    p: argparse.ArgumentParser = service_argparser("robot_sim", RobotSimService.__doc__ or "")
    p.add_argument("--task", help="pick_place, cup_transfer, peg_insertion, box_organizing")
    p.add_argument("--obstacles", action="store_true", help="the unseen-obstacles variant")
    p.add_argument("--episodes", type=int, help="episodes to run (0: until stopped)")
    p.add_argument("--seed", type=int)
    p.add_argument("--clock", choices=["realtime", "stepped"])
    p.add_argument("--delay", type=int, help="stepped clock: chunk for step t takes effect at t + delay")
    p.add_argument("--shift", type=int, help="force a shift of the future-action condition by s steps")
    p.add_argument("--log-dir", dest="log_dir", help="write per-episode logs here")
    p.add_argument("--record", help="write a video of camera ext0 to this .mp4")
    p.add_argument("--viewer", action="store_true", help="open MuJoCo's passive viewer (needs a display)")
    p.add_argument("--driver", help="sim (default), ideal, or package.module:Class of a hardware driver")
    return run_service(RobotSimService, argv, parser=p)
