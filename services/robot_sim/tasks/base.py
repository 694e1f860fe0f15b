"""Common machinery of the simulated tasks: scene assembly, object poses, obstacles, observation.

A task contributes its objects (MJCF bodies), a seeded randomized reset, the task part of the
observation vector, a success predicate and a time limit. The base class assembles the full scene
(table, arm, cameras, objects, optional obstacles) and keeps the sticky per-episode state that
some predicates need (spills, placement order), updated once per control tick.

Observation vector (float32), common prefix for every task:
``ee_pos(3), ee_rot6d(6), gripper(1)`` followed by the task's components, listed in ``obs_keys``.
"""

from __future__ import annotations

from dataclasses import dataclass

import os

# Headless offscreen rendering; must be chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np

from common.geometry import matrix_to_rot6d, quat_to_matrix
from services.robot_sim.arm import HOME_Q, ArmConfig, arm_xml

EE_KEYS = [("ee_pos", 3), ("ee_rot6d", 6), ("gripper", 1)]
MAX_OBSTACLES = 2
# Obstacle shapes (MuJoCo box half-extents): a pillar across the carry path and a block hanging
# across the approach path. Sizes are fixed so the collision structures never need rebuilding.
# The pillar is 18 cm tall: above the carry height (TCP 11-16 cm with the object below it), so
# it blocks the policy's path, but below the arm's wrist when the hand is down at a grasp (the
# wrist is ~20 cm above the TCP). A 32 cm pillar next to the object left no top-down grasp the
# arm could reach without resting its wrist on the pillar.
PILLAR_SIZE = np.array([0.03, 0.08, 0.09])
# Clearance between the pillar and the objects' footprints the placement aims for (the palm is
# 20 cm wide: at 8 cm it touched the pillar in grasps across the path), and the shortest carry
# path an obstacle episode draws (the objects are redrawn from the task's own distribution
# until the pillar fits between them with that clearance).
PILLAR_CLEARANCE = 0.11
OBSTACLE_MIN_PATH = 0.34
# |task observation| beyond this (m, or unit-vector components) means an object left the scene
OBJECT_LOST_M = 5.0
BLOCK_SIZE = np.array([0.05, 0.05, 0.04])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def lookat_xyaxes(pos, target) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with z up."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(-f, x)
    return " ".join(f"{v:.5f}" for v in np.concatenate([x, y]))


def segment_box_intersects(p0, p1, center, quat, half, margin: float = 0.0) -> bool:
    """Whether segment p0-p1 meets an oriented box (slab test in the box frame)."""
    R = quat_to_matrix(np.asarray(quat, float))
    a = R.T @ (np.asarray(p0, float) - center)
    b = R.T @ (np.asarray(p1, float) - center)
    d = b - a
    t0, t1 = 0.0, 1.0
    h = np.asarray(half, float) + margin
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if abs(a[k]) > h[k]:
                return False
            continue
        ta, tb = (-h[k] - a[k]) / d[k], (h[k] - a[k]) / d[k]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            return False
    return True


@dataclass
class Obstacle:
    kind: str
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray

    def as_dict(self) -> dict:
        return {
            "kind": self.kind,
            "pos": [float(v) for v in self.pos],
            "quat": [float(v) for v in self.quat],
            "size": [float(v) for v in self.size],
        }


class Task:
    """Base class. Subclasses set ``name``, ``time_limit``, ``task_keys`` and implement the hooks."""

    name = "base"
    time_limit = 20.0  # seconds
    task_keys: list[tuple[str, int]] = []

    def __init__(self, obstacles: bool = False, n_obstacles: int = 1, arm_cfg: ArmConfig = ArmConfig()):
        if n_obstacles not in (1, 2):
            raise ValueError(f"n_obstacles must be 1 or 2, got {n_obstacles}")
        self.use_obstacles = bool(obstacles)
        self.n_obstacles = int(n_obstacles)
        self.arm_cfg = arm_cfg
        self.m: mujoco.MjModel | None = None
        self.d: mujoco.MjData | None = None
        self._obstacles: list[Obstacle] = []

    # ------------------------------------------------------------------ layout
    @property
    def obs_keys(self) -> list[tuple[str, int]]:
        return EE_KEYS + list(self.task_keys)

    @property
    def obs_dim(self) -> int:
        return sum(n for _, n in self.obs_keys)

    # ------------------------------------------------------------------ scene
    def objects_xml(self) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def build_xml(self) -> str:
        body, act = arm_xml(self.arm_cfg)
        obst = ""
        if self.use_obstacles:
            for i in range(MAX_OBSTACLES):
                size = PILLAR_SIZE if i == 0 else BLOCK_SIZE
                obst += (
                    f'<body name="obstacle{i}" pos="0 0 -1"><geom name="obstacle{i}" type="box" '
                    f'size="{size[0]} {size[1]} {size[2]}" rgba=".85 .2 .2 1" contype="1" conaffinity="1"/></body>'
                )
        cam0 = lookat_xyaxes([1.15, -0.55, 0.65], [0.5, 0.0, 0.05])
        cam1 = lookat_xyaxes([1.15, 0.55, 0.65], [0.5, 0.0, 0.05])
        return f"""
<mujoco model="lago_{self.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="1024"/></visual>
  <default><geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="1 0.01 0.001"/></default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1=".6 .7 .8" rgb2=".2 .2 .25" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1=".55 .45 .35" rgb2=".5 .4 .3" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.4 0 1.6" dir="0 0 -1" directional="true" diffuse=".7 .7 .7"/>
    <light pos="1.0 -0.6 1.0" dir="-0.6 0.5 -0.6" diffuse=".3 .3 .3"/>
    <geom name="table" type="box" size="0.8 0.8 0.02" pos="0.35 0 -0.02" material="table"/>
    <camera name="ext0" pos="1.15 -0.55 0.65" xyaxes="{cam0}" fovy="50"/>
    <camera name="ext1" pos="1.15 0.55 0.65" xyaxes="{cam1}" fovy="50"/>
    {body}
    {self.objects_xml()}
    {obst}
  </worldbody>
  <actuator>{act}</actuator>
</mujoco>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Attach to the compiled model (look up ids once)."""
        self.m, self.d = model, data
        self.obstacle_geoms = np.array(
            [model.geom(f"obstacle{i}").id for i in range(MAX_OBSTACLES)] if self.use_obstacles else [], dtype=int
        )

    # ------------------------------------------------------------------ object poses
    def set_free(self, joint: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        j = self.m.joint(joint).id
        a, v = self.m.jnt_qposadr[j], self.m.jnt_dofadr[j]
        self.d.qpos[a : a + 3] = pos
        self.d.qpos[a + 3 : a + 7] = quat
        self.d.qvel[v : v + 6] = 0.0

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.m.body(body).id
        return self.d.xpos[b].copy(), self.d.xmat[b].reshape(3, 3).copy()

    def pose_obs(self, body: str) -> np.ndarray:
        p, R = self.body_pose(body)
        return np.concatenate([p, matrix_to_rot6d(R)])

    def set_static(self, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        b = self.m.body(body).id
        self.m.body_pos[b] = pos
        self.m.body_quat[b] = quat

    # ------------------------------------------------------------------ episode
    def reset(self, rng: np.random.Generator) -> None:
        """Randomize objects and (if enabled) obstacles; the caller runs mj_forward after."""
        self.reset_objects(rng)
        mujoco.mj_kinematics(self.m, self.d)  # object poses below are read from the new state
        if self.use_obstacles:
            for _ in range(50):
                a, b = self.carry_path()
                if np.linalg.norm(b - a) >= OBSTACLE_MIN_PATH:
                    break
                self.reset_objects(rng)
                mujoco.mj_kinematics(self.m, self.d)
        self._obstacles = []
        if self.use_obstacles:
            self._place_obstacles(rng)
        self.reset_state()

    def reset_objects(self, rng: np.random.Generator) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset_state(self) -> None:
        """Clear sticky per-episode state."""

    def update(self) -> None:
        """Per-control-tick bookkeeping (spills, order of placement)."""

    def task_obs(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def success(self) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def failed(self) -> bool:
        """An unrecoverable failure (e.g. spilled tea); ends the episode."""
        return False

    # ------------------------------------------------------------------ obstacles
    def carry_path(self) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - abstract
        """(object xy, goal xy) of the main transport, on the table."""
        raise NotImplementedError

    def _place_obstacles(self, rng: np.random.Generator) -> None:
        """Put a pillar across the object->goal path; optionally a block on the approach path."""
        a, b = self.carry_path()
        d = b - a
        yaw = float(np.arctan2(d[1], d[0]))
        q = yaw_quat(yaw)  # box x (thin) along the path, y (wide) across it
        keep = self.keepout_points()
        Rt = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])  # world -> pillar (xy)
        best, best_clear = None, -np.inf
        for _ in range(40):
            f = rng.uniform(0.35, 0.65)
            c = a + f * d
            # Clearance of the task's objects from the pillar footprint (negative: overlap).
            loc = (keep - c) @ Rt.T
            out = np.maximum(np.abs(loc) - PILLAR_SIZE[:2], 0.0)
            clear = float(np.min(np.linalg.norm(out, axis=1))) if len(loc) else np.inf
            if clear > best_clear:
                best, best_clear = c, clear
            if clear >= PILLAR_CLEARANCE:
                break
        c = best
        pos = np.array([c[0], c[1], PILLAR_SIZE[2]])
        self.set_static("obstacle0", pos, q)
        self._obstacles.append(Obstacle("box", pos, q, PILLAR_SIZE.copy()))
        if self.n_obstacles == 2:
            ee0 = self.initial_ee
            obj = np.array([a[0], a[1], 0.05])
            c2 = ee0 + rng.uniform(0.45, 0.6) * (obj - ee0)
            d2 = obj - ee0
            q2 = yaw_quat(float(np.arctan2(d2[1], d2[0])))
            self.set_static("obstacle1", c2, q2)
            self._obstacles.append(Obstacle("box", c2, q2, BLOCK_SIZE.copy()))
        else:
            self.set_static("obstacle1", np.array([0.0, 0.0, -1.0]))

    def keepout_points(self) -> np.ndarray:
        """(K, 2) points of the objects' footprints an obstacle must stay clear of."""
        return np.zeros((0, 2))

    def obstacles(self) -> list[dict]:
        return [o.as_dict() for o in self._obstacles]

    #: set by the simulator before reset: the EE position at the start of an episode
    initial_ee = np.array([0.31, 0.0, 0.49])

    # ------------------------------------------------------------------ expert helpers
    def expert_jobs(self) -> list:  # pragma: no cover - abstract
        """The task as a list of ``services.robot_sim.expert.Job`` for the scripted expert."""
        raise NotImplementedError


def footprint(center, half, yaw: float = 0.0) -> np.ndarray:
    """Corner, edge-midpoint and centre points of a rectangle footprint (9, 2)."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    g = np.array([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], float) * np.asarray(half, float)
    return np.asarray(center, float)[:2] + g @ R.T


def sample_xy(rng: np.random.Generator, lo, hi) -> np.ndarray:
    return np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])])


def sample_pair(rng: np.random.Generator, lo, hi, dmin: float, dmax: float, tries: int = 200):
    """Two xy points in the box lo-hi with distance in [dmin, dmax]."""
    for _ in range(tries):
        a, b = sample_xy(rng, lo, hi), sample_xy(rng, lo, hi)
        if dmin <= np.linalg.norm(a - b) <= dmax:
            return a, b
    raise RuntimeError("could not sample a point pair; widen the region")


#: the arm's bodies whose geoms the planner keeps clear of obstacles (beyond its hand sphere):
#: the forearm onwards; the upper arm stays behind the workspace's near edge
ARM_PART_BODIES = ("link4", "link5", "link6", "link7", "hand", "finger_l_body", "finger_r_body")
#: the parts after the last joint: they turn with the hand (the fingers only slide in it)
HAND_RIGID_BODIES = ("link7", "hand", "finger_l_body", "finger_r_body")


def geom_capsule(model, data, g: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule (a, b, radius) in world coordinates that contains geom ``g`` (capsule or box):
    a capsule is itself; a box becomes the capsule along its longest axis, as long as the box,
    with the radius of its cross-section's corner (so it contains the box)."""
    x = data.geom_xpos[g]
    R = data.geom_xmat[g].reshape(3, 3)
    size = model.geom_size[g]
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return x - R[:, 2] * size[1], x + R[:, 2] * size[1], float(size[0])
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        k = int(np.argmax(size))
        rest = [i for i in range(3) if i != k]
        return x - R[:, k] * size[k], x + R[:, k] * size[k], float(np.hypot(*size[rest]))
    raise ValueError(f"geom {g}: only capsules and boxes describe the arm, got type {model.geom_type[g]}")


class TaskEpisode:
    """The episode API the robot_sim shell uses, delegated to ``self.task`` (see docs/HARDWARE.md).

    A robot that runs a task supplies ``task``, ``ticks`` and ``control_hz`` (and, for
    :meth:`draw_initial_state`, ``model``, ``data`` and ``arm``).
    """

    def draw_initial_state(self, seed: int, propagate) -> np.ndarray:  # noqa: ANN001
        """Reset MuJoCo and draw the episode's initial state from ``seed``: the arm's joints
        first, then the task's objects. Every robot draws in this one order, so a seed means
        the same objects on the simulator and the ideal arm. ``propagate(model, data)`` updates
        the derived quantities (``mj_forward`` or ``mj_kinematics``). Returns the arm joints."""
        rng = np.random.default_rng(int(seed))
        mujoco.mj_resetData(self.model, self.data)
        q0 = HOME_Q + rng.uniform(-0.05, 0.05, size=7)
        self.arm.set_joints(q0, gripper=1.0)
        propagate(self.model, self.data)
        self.task.initial_ee = self.arm.ee_pos()
        self.task.reset(rng)
        propagate(self.model, self.data)
        return q0

    @property
    def time(self) -> float:
        """Episode time in seconds."""
        return self.ticks / self.control_hz

    @property
    def time_limit(self) -> float:
        return self.task.time_limit

    def success(self) -> bool:
        return bool(self.task.success())

    def failed(self) -> bool:
        return bool(self.task.failed()) or self.object_lost()

    def object_lost(self) -> bool:
        """An object left the scene (non-finite or metres away): an unstable contact, e.g. one
        squeezed between the fingers and an obstacle, threw it. Unrecoverable."""
        obs = np.asarray(self.task.task_obs(), dtype=np.float64)
        return bool(not np.all(np.isfinite(obs)) or np.abs(obs).max() > OBJECT_LOST_M)

    def done(self) -> bool:
        """Success, unrecoverable failure, or the time limit reached."""
        return self.success() or self.failed() or self.time >= self.time_limit

    def obstacles(self) -> list[dict]:
        """Obstacles of this episode in the shared scene format (empty without the flag)."""
        return self.task.obstacles()

    def arm_parts(self) -> list[dict]:
        """The arm's geoms from the forearm on (:data:`ARM_PART_BODIES`) as capsules
        ``{"name", "a", "b", "radius", "rigid"}``, ``a``/``b`` offsets from the TCP in world
        axes, for the current joint positions (the ``scene`` message's ``arm``); ``rigid``: the
        part turns with the hand (:data:`HAND_RIGID_BODIES`)."""
        if not hasattr(self, "_arm_geoms"):
            bodies = {self.model.body(n).id: n for n in ARM_PART_BODIES}
            self._arm_geoms = [
                (g, bodies[self.model.geom_bodyid[g]])
                for g in range(self.model.ngeom)
                if self.model.geom_bodyid[g] in bodies and self.model.geom_contype[g] != 0
            ]
        tcp = self.arm.ee_pos()
        out = []
        for g, name in self._arm_geoms:
            a, b, r = geom_capsule(self.model, self.data, g)
            out.append({"name": name, "a": a - tcp, "b": b - tcp, "radius": r, "rigid": name in HAND_RIGID_BODIES})
        return out

    @property
    def obs_keys(self) -> list[tuple[str, int]]:
        return self.task.obs_keys

    @property
    def obs_dim(self) -> int:
        return self.task.obs_dim
