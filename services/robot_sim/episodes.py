"""robot_sim's control thread: the episode loop, its end (outcome, metrics, the fault latch) and
its recording (the episode log and the video). The service (``server.py``) only wires the driver,
the executor and the topics; it hands this module publish callables and the stop event.

Per episode: ``reset(seed)``, ``start_episode``, the ``start`` event, the scene and the first
state; then one action step of ticks at a time, publishing ``exec/state`` after each step and the
scene every 10 steps, until the driver says ``done()``, the executor latches a fault (the
controlled stop runs to rest first), the stepped clock waits ``chunk_timeout_s`` for a chunk, or
the service stops. The ``end`` event carries the outcome and metrics; the log and video follow.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from common.episode_log import EpisodeLog, episode_paths
from common.execution import DriverFaultError, Executor, ExecutorConfig
from common.geometry import matrix_to_rot6d, rot6d_to_matrix
from common.messages import ArmPart, EpisodeEvent, FaultStatus, Obstacle, Scene
from services.robot_sim.latch import FaultLatch

log = logging.getLogger("lago.robot_sim")

#: the publishers the loop uses: "state" (an ExecutorState), "scene", "episode", "fault"
Publish = dict[str, Callable[[Any], None]]


class EpisodeRunner:
    """Runs the episodes of one robot_sim process on the control thread.

    ``latch`` is the fault latch of a non-simulated robot (None for a simulated one: a fault then
    ends the episode and the next one starts). ``clear_request`` is set by the service when an
    operator's ``ClearFault`` arrives, with ``clear_by`` naming them.
    """

    def __init__(self, robot, p, config, exec_cfg: ExecutorConfig, latch: FaultLatch | None, stop: threading.Event):
        self.robot, self.p, self.config, self.exec_cfg = robot, p, config, exec_cfg
        self.latch = latch
        self.stop = stop
        self.results: list[dict] = []
        self.clear_request = threading.Event()
        self.clear_by = ""
        # the scene's id is new for each episode and whenever the arm's shape changed: the
        # planner rebuilds its collision model on a new id only
        self.scene_id = 0
        self._arm_sent: list[ArmPart] | None = None
        self._arm_rot_sent: np.ndarray | None = None
        self._arm_warned = False

    @property
    def latched(self) -> dict | None:
        return None if self.latch is None else self.latch.latched

    def fault_status(self) -> FaultStatus:
        return FaultStatus(latched=False) if self.latch is None else self.latch.status()

    # ------------------------------------------------------------------ the loop
    def control(self, ctx, ex: Executor, pub: Publish) -> None:
        ep = 0
        try:
            while not self.stop.is_set() and (self.p.episodes == 0 or ep < self.p.episodes):
                if not self.wait_for_clear(ctx, ex, pub):  # a latched fault: an operator decides
                    break
                self.results.append(self.episode(ctx, ex, ep, pub))
                ep += 1
        finally:
            # GL contexts belong to the thread that rendered: release them here
            self.robot.close()

    def wait_for_clear(self, ctx, ex: Executor, pub: Publish) -> bool:
        """While a fault is latched: publish it at 1 Hz and wait for an operator; False on stop."""
        if self.latched is None:
            return not self.stop.is_set()
        self.clear_request.clear()
        while not self.stop.is_set():
            ctx.gauges["fault_latched"] = 1.0
            pub["fault"](self.fault_status())
            if self.clear_request.wait(1.0):
                break
        if self.stop.is_set():
            return False
        if ex.fault is not None:
            while not ex.stopped and not self.stop.is_set():  # never clear during the stop itself
                ex.run(n_ticks=1)
            ex.clear_fault()
        log.warning("fault cleared by %s: %s", self.clear_by or "an operator", self.latched.get("reason"))
        self.latch.clear()
        ctx.gauges["fault_latched"] = 0.0
        pub["fault"](self.fault_status())
        return True

    def scene(self, new: bool = False) -> Scene:
        """The scene to publish: a new id when ``new`` (a new episode) or when an arm part moved
        more than ``arm_tolerance_m`` relative to the TCP since the id was given."""
        lim = self.config.limits
        arm, rot = self.arm_parts()
        if new or self._arm_sent is None or _arm_moved(self._arm_sent, arm, self.p.arm_tolerance_m):
            self.scene_id += 1
            self._arm_sent, self._arm_rot_sent = arm, rot
        return Scene(
            scene_id=self.scene_id,
            obstacles=[Obstacle(**o) for o in self.robot.obstacles()],
            workspace_lo=np.asarray(lim.workspace_lo, float),
            workspace_hi=np.asarray(lim.workspace_hi, float),
            arm=self._arm_sent,
            tcp_rot6d=self._arm_rot_sent,
        )

    def arm_parts(self) -> tuple[list[ArmPart], np.ndarray | None]:
        """The driver's arm parts and the hand's orientation (rot6d) they were measured at;
        none (the planner keeps its hand sphere clear only) when it has no such call or its
        answer is refused, said once in the log. The orientation is None without parts that
        turn with the hand."""
        if not self.p.arm_model:
            return [], None
        try:
            parts = [ArmPart(**p) for p in getattr(self.robot, "arm_parts", list)()]
            if not any(p.rigid for p in parts):
                return parts, None
            R = rot6d_to_matrix(np.asarray(self.robot.read_state().ee_rot6d, dtype=np.float64))
            return parts, matrix_to_rot6d(R)  # re-orthonormalized: the message checks it
        except Exception as exc:
            if not self._arm_warned:
                log.error("arm_parts() refused, the planner keeps the hand clear only: %s", exc)
                self._arm_warned = True
            return [], None

    def episode(self, ctx, ex: Executor, ep: int, pub: Publish) -> dict:
        seed = self.p.seed + ep
        if self.latch is not None:  # a process that dies from here on leaves the robot latched
            self.latch.mark_running(ep)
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
        pub["episode"](EpisodeEvent(event="start", episode=ep, task=self.p.task, seed=seed))
        if reason is not None:
            return self._end_aborted(ctx, ex, ep, seed, pub, reason, time.monotonic())
        pub["scene"](self.scene(new=True))
        # the episode's state before its first request: the planner and the refiner start the
        # first chunk at this hold, and must not be left with the last episode's state, or none
        pub["state"](ex.state())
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
                return self._end_aborted(ctx, ex, ep, seed, pub, ex.fault.reason, t_start)
            st = ex.state()
            pub["state"](st)
            if st.step % 10 == 0:
                pub["scene"](self.scene())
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
        outcome = (
            "aborted"
            if reason
            else ("success" if self.robot.success() else ("failure" if self.robot.failed() else "timeout"))
        )
        if self.latch is not None:
            self.latch.ended_cleanly()
        return self._finish(ex, ep, seed, pub, outcome, reason, t_start, frames)

    def _end_aborted(self, ctx, ex: Executor, ep: int, seed: int, pub: Publish, reason: str, t_start: float) -> dict:
        """A driver fault ended the episode: latch it (hardware) or clear it (simulation), report it."""
        f = ex.fault
        rec = {
            "state": "fault",
            "call": None if f is None else f.call,
            "kind": None if f is None else f.kind,
            "episode": ep,
            "reason": reason,
        }
        ctx.counters.inc("driver_faults")
        if self.latch is not None:
            self.latch.latch(rec)
            pub["fault"](self.fault_status())
            log.error(
                "episode %d aborted by a driver fault: %s. The robot is stopped and the fault latched: no "
                "episode starts until `lago clear-fault`",
                ep,
                reason,
            )
        else:
            log.error("episode %d aborted by a driver fault: %s (simulated robot: the next episode starts)", ep, reason)
            if f is not None:
                while not ex.stopped and not self.stop.is_set():
                    ex.run(n_ticks=1)
                ex.clear_fault()
        return self._finish(ex, ep, seed, pub, "aborted", reason, t_start, None)

    def _finish(
        self, ex: Executor, ep: int, seed: int, pub: Publish, outcome: str, reason: str | None, t_start: float, frames
    ) -> dict:
        c = ex.counters
        try:
            t_ep, collisions = float(self.robot.time), float(self.robot.collisions)
        except Exception:  # a broken driver must not hide the episode's end
            t_ep, collisions = float("nan"), float("nan")
        metrics = {
            "time_s": t_ep,
            "steps": float(ex.state().step),
            "collisions": collisions,
            "starvation": float(c.get("starvation_events", 0)),
            "stale": float(c.get("chunks_stale", 0)),
            "requests_lost": float(c.get("requests_lost", 0)),
            "chunks": float(c.get("chunks_accepted", 0)),
            "wall_s": time.monotonic() - t_start,
            "driver_over_budget": float(c.get("driver_over_budget", 0)),
        }
        try:  # contact onsets per arm body, where the driver counts them (the simulator does)
            by_body = dict(getattr(self.robot, "collisions_by_body", {}))
            metrics.update({f"collisions_{b}": float(n) for b, n in by_body.items()})
        except Exception:  # a broken driver must not hide the episode's end
            pass
        metrics = {k: v for k, v in metrics.items() if np.isfinite(v)}
        pub["episode"](
            EpisodeEvent(
                event="end",
                episode=ep,
                task=self.p.task,
                seed=seed,
                outcome=outcome,
                metrics=metrics,
                reason=None if reason is None else reason[:300],
            )
        )
        result = {"episode": ep, "seed": seed, "task": self.p.task, "outcome": outcome, **metrics}
        try:  # each onset's control tick and body, where the driver logs them (the simulator does)
            onsets = [[int(k), str(b)] for k, b in getattr(self.robot, "contact_onsets", [])]
            if onsets:
                result["contact_onsets"] = onsets
        except Exception:  # a broken driver must not hide the episode's end
            pass
        if reason is not None:
            result["reason"] = reason
        if self.p.log_dir:
            try:
                self.write_log(ex, result)
            except Exception as exc:  # e.g. a broken driver's obstacles(): keep the end event
                log.error("episode %d: could not write the episode log: %s", ep, exc)
        if frames:
            self.write_video(frames, ep)
        log.info(
            "episode %d (seed %d): %s%s in %.1f s, %d chunks, %d starvation, %d stale, %d collisions",
            ep,
            seed,
            outcome,
            f" ({reason})" if reason else "",
            metrics.get("time_s", float("nan")),
            metrics["chunks"],
            metrics["starvation"],
            metrics["stale"],
            metrics.get("collisions", float("nan")),
        )
        return result

    # ------------------------------------------------------------------ recording
    def write_log(self, ex: Executor, result: dict) -> None:
        d = Path(self.p.log_dir)
        d.mkdir(parents=True, exist_ok=True)
        npz, summary = episode_paths(d, result["episode"])
        EpisodeLog.from_executor(ex.executed_log(), ex.boundaries, self.exec_cfg.T_f, self.robot.obstacles()).save(npz)
        summary.write_text(json.dumps(result, indent=1))

    def write_video(self, states: list, ep: int) -> None:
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


def _arm_moved(old: list[ArmPart], new: list[ArmPart], tol: float) -> bool:
    if len(old) != len(new):
        return True
    return any(
        float(np.max(np.abs(o.a - n.a))) > tol or float(np.max(np.abs(o.b - n.b))) > tol or o.radius != n.radius
        for o, n in zip(old, new)
    )
