"""A kinematic ideal arm behind :class:`common.robot.Robot`: the reference "hardware" driver.

What it models, and nothing more:

- **Command latency.** A command takes effect ``command_latency_s`` after it was sent (a FIFO of
  commands, one per control tick), like the transport and servo delay of a real arm.
- **Tracking lag.** The end-effector pose follows the (delayed) commanded pose with a first-order
  lag of time constant ``tracking_tau_s``: position exponentially, orientation by a geodesic
  (slerp-like) step on SO(3). The gripper opening follows its command the same way with
  ``gripper_tau_s``. No joints, no dynamics, no contacts.
- **Objects without physics.** The task (``services.robot_sim.tasks``) builds its scene and
  randomizes the initial object poses exactly as in the simulator (same seed, same poses). After
  that, objects stay where they are unless *grasped*: the gripper is closed (opening below
  ``grasp_close``) while the TCP is within ``grasp_radius_m`` of an object's grasp point (the body
  origin plus the expert's grasp height). A grasped object keeps its pose relative to the TCP.
  Opening the gripper (above ``grasp_release``) lets it go; it drops straight down to the height
  it rested at when the episode began. Loose parts that sit in a graspable object (the tea in
  the cup) move with it.
- **Obstacles.** The task's obstacles are placed as in the simulator; a collision is counted when
  the TCP's swept segment over a tick comes within ``tcp_radius_m`` of an obstacle box.

The observation has the simulator's layout (``ee_pos, ee_rot6d, gripper`` followed by the task's
components), so a policy trained in simulation runs on it unchanged. Success uses the task's own
predicate on the kinematic object poses, plus "not holding anything" (there are no finger
contacts to ask).

The MuJoCo model is used for kinematics only (``mj_kinematics``: object poses, optional
rendering with the arm posed by inverse kinematics); ``mj_step`` is never called.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np

from common.config import DEFAULT_TIMING
from common.geometry import matrix_to_quat, matrix_to_rot6d, rot6d_to_matrix
from common.robot import Observation, Robot, RobotState, check_action
from services.robot_sim.arm import FINGER_MAX, ArmConfig, ArmController
from services.robot_sim.tasks import make_task
from services.robot_sim.render import Renderers
from services.robot_sim.tasks.base import TaskEpisode, segment_box_intersects

CAMERAS = ("ext0", "ext1", "wrist")


def _so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (axis * angle)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(c))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * w
    if np.pi - th < 1e-6:  # near pi: take the axis from the symmetric part
        A = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(A)))
        axis = A[:, k] / np.sqrt(max(A[k, k], 1e-12))
        return th * axis / np.linalg.norm(axis)
    return th / (2.0 * np.sin(th)) * w


def _so3_exp(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if th < 1e-9:
        return np.eye(3) + K
    K /= th
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)


class IdealArm(TaskEpisode, Robot):
    """Kinematic arm with command latency and first-order tracking (see the module docstring).

    Args:
        task_name: ``pick_place``, ``cup_transfer``, ``peg_insertion`` or ``box_organizing``.
        seed: seed of the first episode (``reset(seed)`` starts another).
        obstacles: place the unseen-obstacles variant's obstacles.
        images: render ``cameras`` into every observation (arm posed by IK; slow on a CPU).
        n_obstacles: 1 or 2, as in the simulator.
        command_latency_s: delay between :meth:`command` and the command taking effect.
        tracking_tau_s: time constant of the pose's first-order lag (0: exact tracking).
        gripper_tau_s: time constant of the gripper opening's lag.
        grasp_radius_m: TCP distance to an object's grasp point within which closing grasps it.
        grasp_close / grasp_release: gripper openings below which a grasp happens, above which
            the object is let go (hysteresis).
        tcp_radius_m: radius of the TCP for the obstacle collision count.
        control_hz: control rate the executor must run at.
        time_limit_s: episode time limit; default the task's (shorter runs for smoke tests).
    """

    def __init__(
        self,
        task_name: str,
        seed: int = 0,
        obstacles: bool = False,
        images: bool = False,
        n_obstacles: int = 1,
        command_latency_s: float = 0.03,
        tracking_tau_s: float = 0.05,
        gripper_tau_s: float = 0.05,
        grasp_radius_m: float = 0.02,
        grasp_close: float = 0.5,
        grasp_release: float = 0.6,
        tcp_radius_m: float = 0.02,
        control_hz: float = DEFAULT_TIMING.control_hz,
        cameras: tuple[str, ...] = CAMERAS,
        image_size: int = 96,
        time_limit_s: float | None = None,
    ):
        for name, v in (
            ("command_latency_s", command_latency_s),
            ("tracking_tau_s", tracking_tau_s),
            ("gripper_tau_s", gripper_tau_s),
            ("tcp_radius_m", tcp_radius_m),
        ):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not (np.isfinite(grasp_radius_m) and grasp_radius_m > 0):
            raise ValueError(f"grasp_radius_m must be > 0, got {grasp_radius_m!r}")
        if not (0.0 <= grasp_close < grasp_release <= 1.0):
            raise ValueError(
                f"grasp_close/grasp_release: need 0 <= grasp_close < grasp_release <= 1, "
                f"got {grasp_close!r}, {grasp_release!r}"
            )
        if not (np.isfinite(control_hz) and control_hz > 0):
            raise ValueError(f"control_hz must be > 0, got {control_hz!r}")
        for c in cameras:
            if c not in CAMERAS:
                raise ValueError(f"cameras: unknown camera {c!r} (known: {CAMERAS})")
        if time_limit_s is not None and not (np.isfinite(time_limit_s) and time_limit_s > 0):
            raise ValueError(f"time_limit_s must be > 0, got {time_limit_s!r}")
        if image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {image_size}")
        self._time_limit = None if time_limit_s is None else float(time_limit_s)
        self.task_name = task_name
        self.control_hz = float(control_hz)
        self.h = 1.0 / self.control_hz
        self.command_latency_s = float(command_latency_s)
        self.latency_ticks = int(round(self.command_latency_s * self.control_hz))
        self.tracking_tau_s = float(tracking_tau_s)
        self.gripper_tau_s = float(gripper_tau_s)
        self.grasp_radius_m = float(grasp_radius_m)
        self.grasp_close = float(grasp_close)
        self.grasp_release = float(grasp_release)
        self.tcp_radius_m = float(tcp_radius_m)
        self.images = bool(images)
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.task = make_task(task_name, obstacles=obstacles, n_obstacles=n_obstacles)
        self.model = mujoco.MjModel.from_xml_string(self.task.build_xml())
        self.data = mujoco.MjData(self.model)
        self.arm = ArmController(self.model, self.data, ArmConfig(), control_dt=self.h)
        self.task.bind(self.model, self.data)
        self._grasp_dz: dict[str, float] = {}
        self._free = [
            self.model.body(self.model.jnt_bodyid[j]).name
            for j in range(self.model.njnt)
            if self.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        ]
        self._renderers = Renderers(self.model)
        self.reset(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int) -> Observation:
        """Start a new episode; the same seed gives the simulator's initial object poses."""
        self.seed = int(seed)
        q0 = self.draw_initial_state(self.seed, mujoco.mj_kinematics)
        # graspable bodies and their grasp heights: the scripted expert's (needs the reset poses)
        self._grasp_dz = {}
        for j in self.task.expert_jobs():
            self._grasp_dz.setdefault(j.body, float(j.grasp_dz))
        self._pos = self.arm.ee_pos()
        self._R = self.arm.ee_rot()
        self._grip = 1.0
        self._vel = np.zeros(3)
        self._q_vis = q0.copy()
        hold = np.concatenate([self._pos, matrix_to_rot6d(self._R), [self._grip]])
        self._queue: collections.deque = collections.deque([hold.copy() for _ in range(self.latency_ticks)])
        self._target = hold
        self._rest_z = {b: float(self.task.body_pose(b)[0][2]) for b in self._free}
        # loose parts ride on the nearest graspable body (tea in the cup)
        self._passengers: dict[str, list[str]] = {b: [] for b in self._grasp_dz}
        for b in self._free:
            if b in self._grasp_dz or not self._grasp_dz:
                continue
            p = self.task.body_pose(b)[0]
            near = min(self._grasp_dz, key=lambda g: float(np.linalg.norm(self.task.body_pose(g)[0] - p)))
            if np.linalg.norm(self.task.body_pose(near)[0] - p) < 0.15:
                self._passengers[near].append(b)
        self._held: str | None = None
        self._dropped = False
        self._held_rel: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.ticks = 0
        self.collisions = 0
        self.collision_ticks = 0
        self._in_contact = False
        self.task.reset_state()
        return self.observe()

    @property
    def time_limit(self) -> float:
        return self.task.time_limit if self._time_limit is None else self._time_limit

    def success(self) -> bool:
        return self._held is None and bool(self.task.success())

    @property
    def held(self) -> str | None:
        """Name of the grasped body, if any."""
        return self._held

    # ------------------------------------------------------------------ Robot interface
    def arm_parts(self) -> list[dict]:
        """None: the ideal arm is a TCP frame with no arm body (its contacts are the TCP
        sphere's), and its joints are posed only to render."""
        return []

    @property
    def is_simulated(self) -> bool:
        return True  # advance() integrates the kinematic model itself

    def read_state(self) -> RobotState:
        return RobotState(
            ee_pos=self._pos.copy(),
            ee_rot6d=matrix_to_rot6d(self._R),
            ee_vel=self._vel.copy(),
            gripper=float(np.clip(self._grip, 0.0, 1.0)),
        )

    def command(self, action: np.ndarray) -> None:
        a = check_action(action)
        self._queue.append(a)

    def advance(self) -> None:
        # the command sent latency_ticks ticks ago takes effect now
        if len(self._queue) > self.latency_ticks:
            self._target = self._queue.popleft()
        self._integrate(self._target, self.h)

    def _integrate(self, a: np.ndarray, h: float) -> None:
        """Move the kinematic model by ``h`` seconds toward the target ``a`` (one model tick)."""
        k_pos = 1.0 if self.tracking_tau_s == 0 else 1.0 - np.exp(-h / self.tracking_tau_s)
        k_grip = 1.0 if self.gripper_tau_s == 0 else 1.0 - np.exp(-h / self.gripper_tau_s)
        prev = self._pos.copy()
        self._pos = self._pos + k_pos * (a[:3] - self._pos)
        R_cmd = rot6d_to_matrix(a[3:9])
        self._R = self._R @ _so3_exp(k_pos * _so3_log(self._R.T @ R_cmd))
        u, _, vt = np.linalg.svd(self._R)  # keep it a rotation despite rounding
        self._R = u @ vt
        self._grip = float(self._grip + k_grip * (float(np.clip(a[9], 0.0, 1.0)) - self._grip))
        self._vel = (self._pos - prev) / h
        self._update_grasp()
        moved = self._held is not None or self._dropped
        if moved:
            mujoco.mj_kinematics(self.model, self.data)
        self._count_collision(prev, self._pos)
        self.ticks += 1
        self.task.update()

    # ------------------------------------------------------------------ objects
    def _grasp_point(self, body: str) -> np.ndarray:
        p, _ = self.task.body_pose(body)
        return p + np.array([0.0, 0.0, self._grasp_dz[body]])

    def _set_body(self, body: str, pos: np.ndarray, R: np.ndarray) -> None:
        self.task.set_free(body, pos, matrix_to_quat(R))

    def _update_grasp(self) -> None:
        self._dropped = False
        if self._held is None and self._grip < self.grasp_close:
            for b in self._grasp_dz:
                if np.linalg.norm(self._grasp_point(b) - self._pos) <= self.grasp_radius_m:
                    self._held = b
                    self._held_rel = {}
                    for part in [b, *self._passengers.get(b, [])]:
                        p, R = self.task.body_pose(part)
                        self._held_rel[part] = (self._R.T @ (p - self._pos), self._R.T @ R)
                    break
        elif self._held is not None and self._grip > self.grasp_release:
            # let go: every carried part drops straight down by the held body's height above rest
            p, _ = self.task.body_pose(self._held)
            dz = max(0.0, p[2] - self._rest_z[self._held])
            for part in self._held_rel:
                q, R = self.task.body_pose(part)
                self._set_body(part, q - np.array([0.0, 0.0, dz]), R)
            self._held = None
            self._held_rel = {}
            self._dropped = True
            return
        for part, (p_rel, R_rel) in self._held_rel.items():
            self._set_body(part, self._pos + self._R @ p_rel, self._R @ R_rel)

    def _count_collision(self, p0: np.ndarray, p1: np.ndarray) -> None:
        touching = any(
            segment_box_intersects(
                p0, p1, np.asarray(o["pos"]), np.asarray(o["quat"]), np.asarray(o["size"]), margin=self.tcp_radius_m
            )
            for o in self.task.obstacles()
            if o["kind"] == "box"
        )
        if touching:
            self.collision_ticks += 1
            if not self._in_contact:
                self.collisions += 1
        self._in_contact = touching

    # ------------------------------------------------------------------ observation
    def observe(self) -> Observation:
        st = self.read_state()
        low = np.concatenate([st.ee_pos, st.ee_rot6d, [st.gripper], self.task.task_obs()]).astype(np.float32)
        imgs = {c: self.render(c, self.image_size, self.image_size) for c in self.cameras} if self.images else {}
        return Observation(lowdim=low, images=imgs)

    def render(self, camera: str = "ext0", width: int | None = None, height: int | None = None) -> np.ndarray:
        """RGB uint8 (H, W, 3) image; the arm's joints are posed by IK toward the ideal TCP pose."""
        if camera not in CAMERAS:
            raise ValueError(f"camera: unknown camera {camera!r} (known: {CAMERAS})")
        width = width or self.image_size
        height = height or self.image_size
        q = self._q_vis
        for _ in range(10):
            q = np.clip(self.arm.ik_step(q, self._pos, self._R), self.arm.lo, self.arm.hi)
        self._q_vis = q
        self.data.qpos[self.arm.qadr] = q
        self.data.qpos[self.arm.fqadr] = self._grip * FINGER_MAX
        mujoco.mj_kinematics(self.model, self.data)
        return self._renderers.render(self.data, camera, width, height)

    def close(self) -> None:
        self._renderers.close()


class ServoArm(IdealArm):
    """The ideal arm run like hardware: its own servo thread, ``is_simulated = False``.

    The same kinematic model as :class:`IdealArm`, integrated by a thread at ``servo_hz`` against
    the wall clock, whatever the executor does. :meth:`command` only stamps and queues the target
    (it returns at once); a target takes effect ``command_latency_s`` after it arrived.
    :meth:`read_state` returns the servo's latest sample; :meth:`advance` returns at once (the
    executor's realtime clock sleeps to the next tick). ``meas_noise_m`` adds Gaussian noise to
    the measured position. Episode time is the wall time since :meth:`reset`.

    :meth:`reset` places the arm at the task's start pose (the pose the simulator starts in) and
    restarts the servo from rest there: a kinematic model can be put anywhere, a real driver must
    move there with its own motion generator before it returns.

    ``record_commands``: a path; every command received, with its arrival time
    (``time.perf_counter``) and the number of resets before it, is written there as npz (``t``,
    ``cmd``, ``reset``) by :meth:`close`, for measuring the commanded motion against the wall clock.
    """

    def __init__(
        self,
        task_name: str,
        seed: int = 0,
        servo_hz: float = 500.0,
        meas_noise_m: float = 0.0,
        record_commands: str | None = None,
        **kw,
    ):
        if not (np.isfinite(servo_hz) and servo_hz > 0):
            raise ValueError(f"servo_hz must be > 0, got {servo_hz!r}")
        if not (np.isfinite(meas_noise_m) and meas_noise_m >= 0):
            raise ValueError(f"meas_noise_m must be finite and >= 0, got {meas_noise_m!r}")
        self.servo_hz = float(servo_hz)
        self.meas_noise_m = float(meas_noise_m)
        self.record_commands = record_commands
        self._lock = threading.RLock()
        self._stop_servo = threading.Event()
        self._thread: threading.Thread | None = None
        self._received: list[tuple[float, np.ndarray, int]] = []
        self._resets = -1  # episodes since construction (the constructor's reset is -> 0)
        self._rng = np.random.default_rng(seed)
        self._closed = False
        super().__init__(task_name, seed=seed, **kw)
        self._thread = threading.Thread(target=self._servo, name="servo", daemon=True)
        self._thread.start()

    @property
    def is_simulated(self) -> bool:
        return False  # the servo thread moves the arm in wall time

    def reset(self, seed: int) -> Observation:
        with self._lock:
            self._pending: collections.deque = collections.deque()  # (arrival time, target)
            self._servo_ticks = 0  # the episode's time starts now
            self._resets += 1
            return super().reset(seed)

    @property
    def time(self) -> float:
        with self._lock:
            return self._servo_ticks / self.servo_hz

    def read_state(self) -> RobotState:
        with self._lock:
            st = super().read_state()
        if self.meas_noise_m > 0:
            st = RobotState(st.ee_pos + self._rng.normal(0.0, self.meas_noise_m, 3), st.ee_rot6d, st.ee_vel, st.gripper)
        return st

    def observe(self) -> Observation:
        with self._lock:
            return super().observe()

    def command(self, action: np.ndarray) -> None:
        t = time.perf_counter()
        a = check_action(action)
        with self._lock:
            self._pending.append((t, a))
            if self.record_commands:
                self._received.append((t, a.copy(), self._resets))

    def advance(self) -> None:
        return  # the world moves by itself

    def success(self) -> bool:
        with self._lock:
            return super().success()

    def failed(self) -> bool:
        with self._lock:
            return super().failed()

    def done(self) -> bool:
        with self._lock:
            return super().done()

    def _servo(self) -> None:
        h = 1.0 / self.servo_hz
        nxt = time.perf_counter()
        while not self._stop_servo.is_set():
            nxt += h
            delay = nxt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -h:
                nxt = time.perf_counter()  # a stalled servo does not replay its missed periods
            now = time.perf_counter()
            with self._lock:
                while self._pending and self._pending[0][0] <= now - self.command_latency_s:
                    self._target = self._pending.popleft()[1]
                self._integrate(self._target, h)
                self._servo_ticks += 1

    def close(self) -> None:
        """Stop the servo, write the command record; safe to call more than once."""
        self._stop_servo.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with self._lock:
            if self.record_commands and not self._closed and self._received:
                path = Path(self.record_commands)
                path.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(
                    path,
                    t=np.array([r[0] for r in self._received]),
                    cmd=np.stack([r[1] for r in self._received]),
                    reset=np.array([r[2] for r in self._received]),
                )
            self._closed = True
        super().close()


__all__ = ["IdealArm", "ServoArm"]
