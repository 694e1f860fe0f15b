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
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from common.execution import DriverFaultError, Executor, ExecutorConfig, ExecutorState, Request
from common.keys import alive_key, alive_pattern, service_of_alive_key
from common.messages import (ClearFault, EpisodeEvent, ExecChunk, ExecState, FaultStatus, Obstacle, PolicyRequest, Scene,
                             TrajectoryMsg)
from common.service import Service, ServiceContext, run_service, service_argparser
from common.episode_log import EpisodeLog, episode_paths
from common.transport import ChunkOrder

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
    images: bool = False
    episodes: int = Field(1, ge=0)  # 0: run episodes until stopped
    seed: int = 0
    clock: Literal["realtime", "stepped"] = "realtime"
    delay: int = Field(0, ge=0, le=15)  # stepped: the chunk for step t takes effect at t + delay
    shift: int = Field(0, ge=0, le=8)  # forced A^c shift (experiments)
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
        episode=s.episode, step=s.step, ee_pos=np.asarray(s.ee_pos, np.float64), ee_vel=np.asarray(s.ee_vel, np.float64),
        ee_acc=np.asarray(s.ee_acc, np.float64), gripper=float(np.clip(s.gripper, 0.0, 1.0)),
        committed_start_step=s.committed_start_step, committed=np.asarray(s.committed, np.float32).reshape(-1, 10)[:64],
        committed_traj=None if s.committed_traj is None else TrajectoryMsg.from_trajectory(s.committed_traj),
        cmd_pos=np.asarray(s.cmd_pos, np.float64), cmd_vel=np.asarray(s.cmd_vel, np.float64),
        cmd_acc=np.asarray(s.cmd_acc, np.float64),
        active_chunk=s.active_chunk, delta_last=s.delta_last, t_d=s.t_d, delta_hist=hist,
        counters={k: int(v) for k, v in list(s.counters.items())[:64]},
        last_request_id=s.last_request_id,
    )


def request_message(r: Request) -> PolicyRequest:
    return PolicyRequest(request_id=r.request_id, episode=r.episode, obs_step=r.obs_step, obs=r.observations,
                         images=dict(r.images), future_actions=r.future_actions, deadline_step=r.deadline_step,
                         effect_step=r.effect_step, effect_pva=r.effect_pva)


def make_robot(p: RobotSimParams):
    """The episode-capable Robot selected by ``p.driver`` (see docs/HARDWARE.md for the contract)."""
    kw = dict(seed=p.seed, obstacles=p.obstacles, images=p.images, n_obstacles=p.n_obstacles, **p.driver_params)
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
            config.timing, config.limits, config.watchdog, mode=self.p.clock, stepped_delay=self.p.delay,
            forced_shift=self.p.shift, rt_priority=self.p.rt_priority if self.p.clock == "realtime" else 0,
        )
        self.stop = threading.Event()
        self.results: list[dict] = []
        self.hardware = not self.robot.is_simulated
        self.fault_path = Path(os.path.expanduser(self.p.fault_file.format(robot_id=config.robot_id)))
        self.latched: dict | None = None  # the fault an operator must clear before the next episode
        self.clear_request = threading.Event()
        self.clear_by: str = ""
        if self.hardware and self.fault_path.exists():
            self.latched = self._read_latch()
            log.error("driver fault latched from before this process started: %s; no episode starts until "
                      "`lago clear-fault`", self.latched["reason"])

    # ------------------------------------------------------------------ fault latch
    def _read_latch(self) -> dict:
        try:
            rec = json.loads(self.fault_path.read_text())
        except (OSError, ValueError) as exc:
            rec = {"state": "fault", "reason": f"unreadable fault file {self.fault_path}: {exc}"}
        if rec.get("state") == "running":
            ep = int(rec.get("episode", -1))
            rec = {"state": "fault", "call": None, "kind": "exited", "episode": ep,
                   "reason": f"robot_sim exited during episode {ep} without a controlled stop"}
        rec.setdefault("reason", "driver fault")
        return rec

    def _write_latch(self, rec: dict) -> None:
        self.fault_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.fault_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec))
        os.replace(tmp, self.fault_path)  # never a half-written latch

    def _fault_status(self) -> FaultStatus:
        f = self.latched
        if f is None:
            return FaultStatus(latched=False)
        return FaultStatus(latched=True, call=f.get("call"), kind=f.get("kind"), reason=str(f.get("reason", ""))[:300],
                           episode=max(int(f.get("episode", -1)), -1))

    def _wait_for_clear(self, ctx: ServiceContext, ex: Executor, pubs: dict) -> bool:
        """While a fault is latched: publish it at 1 Hz and wait for an operator; False on stop."""
        if self.latched is None:
            return not self.stop.is_set()
        self.clear_request.clear()
        while not self.stop.is_set():
            ctx.gauges["fault_latched"] = 1.0
            pubs["fault"].put(self._fault_status())
            if self.clear_request.wait(1.0):
                break
        if self.stop.is_set():
            return False
        if ex.fault is not None:
            while not ex.stopped and not self.stop.is_set():  # never clear during the stop itself
                ex.run(n_ticks=1)
            ex.clear_fault()
        log.warning("fault cleared by %s: %s", self.clear_by or "an operator", self.latched.get("reason"))
        self.latched = None
        try:
            self.fault_path.unlink()
        except FileNotFoundError:
            pass
        ctx.gauges["fault_latched"] = 0.0
        pubs["fault"].put(self._fault_status())
        return True

    # ------------------------------------------------------------------ control thread
    def _scene(self, scene_id: int) -> Scene:
        lim = self.config.limits
        return Scene(scene_id=scene_id, obstacles=[Obstacle(**o) for o in self.robot.obstacles()],
                     workspace_lo=np.asarray(lim.workspace_lo, float), workspace_hi=np.asarray(lim.workspace_hi, float))

    def _episode(self, ctx: ServiceContext, ex: Executor, ep: int, pubs: dict) -> dict:
        seed = self.p.seed + ep
        if self.hardware:  # a process that dies from here on leaves the robot latched
            self._write_latch({"state": "running", "episode": ep, "pid": os.getpid()})
        reason = None
        try:
            self.robot.reset(seed)
        except Exception as exc:  # the driver could not reach the start pose: a fault like any other
            reason = f"reset() raised {type(exc).__name__}: {exc}"
            ex.report_fault("reset", "raised", reason)
        if reason is None:
            try:
                ex.start_episode(ep)
            except DriverFaultError as exc:
                reason = str(exc)
        pubs["episode"].put(EpisodeEvent(event="start", episode=ep, task=self.p.task, seed=seed))
        if reason is not None:
            return self._end_aborted(ctx, ex, ep, seed, pubs, reason, time.monotonic())
        scene = self._scene(scene_id=ep + 1)
        pubs["scene"].put(scene)
        # the episode's state before its first request: the planner and the refiner start the
        # first chunk at this hold, and must not be left with the last episode's state, or none
        pubs["state"].put(state_message(ex.state()))
        R = self.exec_cfg.ticks_per_step
        frames = [] if self.p.record and hasattr(self.robot, "data") else None
        t_start = time.monotonic()
        aborted = False
        over_seen = 0
        while not self.stop.is_set():
            try:
                if self.robot.done():
                    break
            except Exception as exc:  # the episode API is the driver too
                ex.report_fault("done", "raised", f"done() raised {type(exc).__name__}: {exc}")
            t_wait = time.monotonic()
            ex.run(n_ticks=R, stop=self.stop)
            for call, ms in ex.pop_driver_samples().items():
                for m in ms:
                    ctx.latency.add(f"driver_{call}", m)
            over = ex.counters.get("driver_over_budget", 0)
            if over > over_seen:
                ctx.counters.inc("driver_over_budget", over - over_seen)
                over_seen = over
            if ex.fault is not None:
                while not ex.stopped and not self.stop.is_set():
                    ex.run(n_ticks=R, stop=self.stop)  # the controlled stop, to rest
                return self._end_aborted(ctx, ex, ep, seed, pubs, ex.fault.reason, t_start)
            st = ex.state()
            pubs["state"].put(state_message(st))
            if st.step % 10 == 0:
                pubs["scene"].put(scene)
            if frames is not None:
                # keep the joint state only; frames are rendered after the episode so the
                # (slow, CPU) renderer never delays the control loop
                frames.append(np.array(self.robot.data.qpos, copy=True))
            if self.p.clock == "stepped" and time.monotonic() - t_wait > self.p.chunk_timeout_s:
                log.error("episode %d: no chunk for %.0f s; aborting", ep, self.p.chunk_timeout_s)
                aborted = True
                break
            ctx.gauges["step"] = st.step
            ctx.gauges["delta_last"] = st.delta_last
        reason = None
        if aborted:
            reason = f"no chunk for {self.p.chunk_timeout_s:.0f} s"
        elif self.stop.is_set():
            reason = "stopped"
        outcome = "aborted" if reason else (
            "success" if self.robot.success() else ("failure" if self.robot.failed() else "timeout"))
        if self.hardware:
            try:
                self.fault_path.unlink()  # a clean end: no longer running
            except FileNotFoundError:
                pass
        return self._finish(ex, ep, seed, pubs, outcome, reason, t_start, frames)

    def _end_aborted(self, ctx: ServiceContext, ex: Executor, ep: int, seed: int, pubs: dict, reason: str,
                     t_start: float) -> dict:
        """A driver fault ended the episode: latch it (hardware) or clear it (simulation), report it."""
        f = ex.fault
        rec = {"state": "fault", "call": None if f is None else f.call, "kind": None if f is None else f.kind,
               "episode": ep, "reason": reason}
        ctx.counters.inc("driver_faults")
        if self.hardware:
            self._write_latch(rec)
            self.latched = rec
            pubs["fault"].put(self._fault_status())
            log.error("episode %d aborted by a driver fault: %s. The robot is stopped and the fault latched: no "
                      "episode starts until `lago clear-fault`", ep, reason)
        else:
            log.error("episode %d aborted by a driver fault: %s (simulated robot: the next episode starts)", ep, reason)
            if f is not None:
                while not ex.stopped and not self.stop.is_set():
                    ex.run(n_ticks=1)
                ex.clear_fault()
        return self._finish(ex, ep, seed, pubs, "aborted", reason, t_start, None)

    def _finish(self, ex: Executor, ep: int, seed: int, pubs: dict, outcome: str, reason: str | None, t_start: float,
                frames) -> dict:
        c = ex.counters
        try:
            t_ep, collisions = float(self.robot.time), float(self.robot.collisions)
        except Exception:  # a broken driver must not hide the episode's end
            t_ep, collisions = float("nan"), float("nan")
        metrics = {
            "time_s": t_ep, "steps": float(ex.state().step), "collisions": collisions,
            "starvation": float(c.get("starvation_events", 0)), "stale": float(c.get("chunks_stale", 0)),
            "chunks": float(c.get("chunks_accepted", 0)), "wall_s": time.monotonic() - t_start,
            "driver_over_budget": float(c.get("driver_over_budget", 0)),
        }
        metrics = {k: v for k, v in metrics.items() if np.isfinite(v)}
        pubs["episode"].put(EpisodeEvent(event="end", episode=ep, task=self.p.task, seed=seed, outcome=outcome,
                                         metrics=metrics, reason=None if reason is None else reason[:300]))
        result = {"episode": ep, "seed": seed, "task": self.p.task, "outcome": outcome, **metrics}
        if reason is not None:
            result["reason"] = reason
        if self.p.log_dir:
            try:
                self._write_log(ex, result)
            except Exception as exc:  # e.g. a broken driver's obstacles(): keep the end event
                log.error("episode %d: could not write the episode log: %s", ep, exc)
        if frames:
            self._write_video(frames, ep)
        log.info("episode %d (seed %d): %s%s in %.1f s, %d chunks, %d starvation, %d stale, %d collisions", ep, seed,
                 outcome, f" ({reason})" if reason else "", metrics.get("time_s", float("nan")), metrics["chunks"],
                 metrics["starvation"], metrics["stale"], metrics.get("collisions", float("nan")))
        return result

    def _write_log(self, ex: Executor, result: dict) -> None:
        d = Path(self.p.log_dir)
        d.mkdir(parents=True, exist_ok=True)
        ep = result["episode"]
        EpisodeLog.from_executor(ex.executed_log(), ex.boundaries, self.exec_cfg.T_f,
                                 self.robot.obstacles()).save(episode_paths(d, ep)[0])
        episode_paths(d, ep)[1].write_text(json.dumps(result, indent=1))

    def _write_video(self, states: list, ep: int) -> None:
        try:
            import imageio.v2 as imageio
            import mujoco

            frames = []
            for q in states:
                self.robot.data.qpos[:] = q
                mujoco.mj_forward(self.robot.model, self.robot.data)
                frames.append(self.robot.render("ext0", 320, 240))

            path = Path(self.p.record)
            if self.p.episodes != 1:
                path = path.with_name(f"{path.stem}_{ep:03d}{path.suffix}")
            imageio.mimsave(path, frames, fps=int(round(1 / self.config.timing.dt)))
            log.info("video written to %s", path)
        except Exception as exc:  # video is a convenience; never lose the episode over it
            log.warning("could not write video: %s", exc)

    def _control(self, ctx: ServiceContext, ex: Executor, pubs: dict) -> None:
        ep = 0
        try:
            while not self.stop.is_set() and (self.p.episodes == 0 or ep < self.p.episodes):
                if not self._wait_for_clear(ctx, ex, pubs):  # a latched fault: an operator decides
                    break
                self.results.append(self._episode(ctx, ex, ep, pubs))
                ep += 1
        finally:
            # GL contexts belong to the thread that rendered: release them here
            self.robot.close()

    # ------------------------------------------------------------------ event loop
    async def _wait_for_services(self, ctx: ServiceContext) -> bool:
        deadline = time.monotonic() + self.p.wait_timeout_s
        want = set(self.p.wait_for)
        while want and not ctx.stopping.is_set():
            alive = set()
            for name in want:
                replies = await asyncio.to_thread(lambda n=name: list(ctx.transport.session.liveliness().get(
                    alive_key(ctx.transport.robot_id, n), timeout=0.5)))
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
        pubs = {"request": ctx.transport.publisher(PolicyRequest, block=stepped),
                "state": ctx.transport.publisher(ExecState, block=stepped),
                "scene": ctx.transport.publisher(Scene),
                # one-shot, at episode boundaries only: never dropped
                "episode": ctx.transport.publisher(EpisodeEvent, block=True),
                "fault": ctx.transport.publisher(FaultStatus, block=True)}
        self.clears = ctx.transport.subscribe_async(ClearFault, maxsize=4)
        last_req: dict = {}

        def on_request(r: Request) -> None:  # control thread
            try:
                msg = request_message(r)
            except ValueError as exc:
                # an observation the wire refuses (an object thrown out of the scene by an
                # unstable contact): no request; the episode ends as a failure at its next check
                ctx.counters.inc("bad_observations")
                log.error("episode %d step %d: observation not sendable, request dropped: %s", r.episode, r.obs_step,
                          str(exc).splitlines()[-1])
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
            ExecChunk, maxsize=32, accept=ChunkOrder(None, state=ex.stream_position, id_lead=0))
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

        alive_sub = ctx.transport.session.liveliness().declare_subscriber(alive_pattern(ctx.transport.robot_id), on_alive)
        try:
            await self._serve(ctx, ex, pubs, chunks, last_req, back)
        finally:
            try:
                alive_sub.undeclare()
            except Exception:  # already gone with the session
                pass

    async def _serve(self, ctx: ServiceContext, ex: Executor, pubs: dict, chunks, last_req: dict,
                     back: threading.Event) -> None:
        if not await self._wait_for_services(ctx):
            return
        back.clear()
        control = asyncio.create_task(asyncio.to_thread(self._control, ctx, ex, pubs))
        try:
            while not control.done():
                clear = self.clears.get_nowait()
                if clear is not None:
                    if self.latched is not None:
                        self.clear_by = clear.operator
                        self.clear_request.set()
                    else:
                        pubs["fault"].put(self._fault_status())  # nothing latched: say so
                msg = await chunks.get(timeout=0.2)
                if msg is not None:
                    traj = None
                    if msg.trajectory is not None:
                        try:
                            traj = msg.trajectory.to_trajectory()
                        except ValueError as exc:
                            ctx.counters.inc("rejected_trajectories")
                            log.warning("chunk %d: bad trajectory: %s", msg.request_id, exc)
                    status = ex.submit_chunk(msg.request_id, msg.obs_step, actions=msg.actions, trajectory=traj, goal=msg.goal,
                                             meta={"source": msg.source, "trigger": msg.trigger, "inference_ms": msg.inference_ms,
                                                   "plan_ms": msg.plan_ms, "refine_ms": msg.refine_ms})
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
