"""A 7-DoF Panda-like arm with a parallel gripper: MJCF generator and end-effector controller.

Kinematics follow the published modified (Craig) DH parameters of the Franka Panda; the
geometry is made of primitives (capsule links, box fingers). The controller turns end-effector
pose targets into joint position targets with damped least-squares IK at the control rate and
lets stiff, gravity-compensated joint servos track them at the physics rate.

Frames: the TCP (site ``tcp``) sits between the fingertips, its z axis points out of the hand
(down when grasping from above) and its y axis is the finger closing direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import os

# Headless offscreen rendering; must be chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np

from common.geometry import matrix_to_rot6d, rot6d_to_matrix, rotation_error

# Modified DH (a_{i-1}, d_i, alpha_{i-1}) of the Panda, joints 1..7 then the flange.
MDH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
]
FLANGE_D = 0.107
HAND_TCP = 0.1034  # flange to fingertip centre
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QD_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
HOME_Q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
FINGER_MAX = 0.04  # per finger: 8 cm total opening
# TCP pointing down, x forward: the canonical top-down grasp orientation.
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])

ARM_JOINTS = [f"joint{i}" for i in range(1, 8)]
FINGER_JOINTS = ["finger_l", "finger_r"]

# Collision groups: world/objects use bit 0; robot geoms have contype bit 1 and only accept
# bit 0, so the robot collides with the world but never with itself.
ROBOT_COLLISION = 'contype="2" conaffinity="1"'


def yaw_down(yaw: float) -> np.ndarray:
    """Top-down TCP orientation rotated by ``yaw`` about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ R_DOWN


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _rotx_quat(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])


@dataclass(frozen=True)
class ArmConfig:
    """Servo and IK parameters (defaults tuned for 500 Hz physics, 100 Hz control)."""

    kp: tuple = (6000.0, 6000.0, 5000.0, 5000.0, 2000.0, 2000.0, 1500.0)
    kv: tuple = (300.0, 300.0, 220.0, 220.0, 80.0, 80.0, 50.0)
    finger_kp: float = 1500.0
    finger_kv: float = 30.0
    finger_force: float = 40.0  # N per finger, also the grasp force
    link_radius: float = 0.055
    ik_damping: float = 0.02  # DLS lambda
    ik_iters: int = 2  # IK iterations per control tick
    nullspace_gain: float = 0.2  # pull toward home per tick (fraction of the gap)
    rot_weight: float = 0.5  # metres per radian in the task-space error
    limit_margin: float = 0.02  # rad kept clear of each joint limit
    max_pos_step: float = 0.03  # m of task-space error used per IK iteration
    max_rot_step: float = 0.15  # rad of rotation error used per IK iteration
    #: the servos' speed limit at the TCP, on the joint reference (m/s, rad/s). The joint rate
    #: limits alone let an unreachable target swing every joint at once, several m/s at the
    #: hand; the demonstrations peak at 0.55 m/s and 1.25 rad/s. (Torque limits at a real
    #: arm's values would not do it: these stiff, heavily damped servos need more torque than
    #: that for normal tracking.)
    max_tcp_speed: float = 1.5
    max_tcp_rot_speed: float = 3.0
    #: the reference closes on its target no faster than it could stop at it at this deceleration
    #: (m/s^2). Catching up with a command it lags, it otherwise arrives at the hand's full speed
    #: and stops in one tick, and the servos carry the hand several mm past it (out of the
    #: workspace at a face, reports/reliability.md)
    max_tcp_close_decel: float = 5.0
    #: add M(q) times the reference's acceleration to the servo torques (computed-torque
    #: feed-forward); without it the hand lags the reference by mm while it turns or brakes
    inertia_feedforward: bool = True
    home_q: tuple = tuple(HOME_Q.tolist())


def arm_xml(cfg: ArmConfig = ArmConfig()) -> tuple[str, str]:
    """(worldbody fragment, actuator fragment) of the arm and gripper, base at the origin."""
    r = cfg.link_radius
    body_open, body_close = [], []
    # Base: visual only (it never moves, and touching the table is meaningless).
    body_open.append(
        '<body name="link0" pos="0 0 0">'
        '<geom type="cylinder" size="0.07 0.05" pos="0 0 0.05" rgba=".9 .9 .9 1" contype="0" conaffinity="0"/>'
    )
    body_close.append("</body>")
    for i, (a, d, alpha) in enumerate(MDH):
        n = i + 1
        pos = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
        quat = _rotx_quat(alpha)
        # Capsule from the parent's origin to this joint's origin (the link), in the parent frame.
        if np.linalg.norm(pos) > 1e-6:
            start = np.zeros(3)
            if n == 1:
                start = np.array([0.0, 0.0, 0.12])  # keep clear of the table surface
            body_open.append(
                f'<geom type="capsule" fromto="{_fmt(start)} {_fmt(pos)}" size="{r}" '
                f'rgba=".95 .95 .95 1" {ROBOT_COLLISION}/>'
            )
        body_open.append(
            f'<body name="link{n}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">'
            f'<inertial pos="0 0 0" mass="{[3.0, 3.0, 2.5, 2.5, 2.0, 1.5, 0.8][i]}" diaginertia="0.02 0.02 0.02"/>'
            f'<joint name="joint{n}" type="hinge" axis="0 0 1" range="{Q_MIN[i]} {Q_MAX[i]}" '
            f'armature="0.1" damping="1.0"/>'
            # Joint housing along the axis.
            f'<geom type="capsule" fromto="0 0 -0.05 0 0 0.05" size="{r}" rgba=".95 .95 .95 1" {ROBOT_COLLISION}/>'
        )
        body_close.append("</body>")
    # Flange + hand, rotated -pi/4 about z like the Franka Hand.
    hq = np.array([np.cos(-np.pi / 8), 0.0, 0.0, np.sin(-np.pi / 8)])
    fk = cfg.finger_kv
    body_open.append(
        f'<geom type="capsule" fromto="0 0 0 0 0 {FLANGE_D - 0.01}" size="0.045" rgba=".95 .95 .95 1" {ROBOT_COLLISION}/>'
        f'<body name="hand" pos="0 0 {FLANGE_D}" quat="{_fmt(hq)}" gravcomp="1">'
        '<inertial pos="0 0 0.04" mass="0.7" diaginertia="0.003 0.003 0.002"/>'
        f'<geom name="palm" type="box" size="0.025 0.1 0.023" pos="0 0 0.035" rgba=".3 .3 .3 1" {ROBOT_COLLISION}/>'
        f'<site name="tcp" pos="0 0 {HAND_TCP}" size="0.005" rgba="1 0 0 1" group="3"/>'
        '<camera name="wrist" pos="0.07 0 0.03" xyaxes="0 -1 0 -0.97 0 -0.26" fovy="80"/>'
    )
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        # Finger: a bar from the palm to 12 mm beyond the TCP; the pad faces the other finger.
        body_open.append(
            f'<body name="finger_{side}_body" pos="0 0 0.058" gravcomp="1">'
            '<inertial pos="0 0 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
            f'<joint name="finger_{side}" type="slide" axis="0 {sgn} 0" range="0 {FINGER_MAX}" damping="2" armature="0.01"/>'
            f'<geom name="finger_{side}_bar" type="box" size="0.01 0.006 0.02" pos="0 {sgn * 0.012} 0.02" '
            f'rgba=".2 .2 .2 1" {ROBOT_COLLISION}/>'
            f'<geom name="finger_{side}_pad" type="box" size="0.01 0.004 0.022" pos="0 {sgn * 0.005} {HAND_TCP - 0.058 - 0.010}" '
            f'rgba=".15 .15 .15 1" friction="2.0 0.02 0.002" condim="4" solref="0.01 1" solimp="0.95 0.99 0.001" '
            f"{ROBOT_COLLISION}/>"
            "</body>"
        )
    body_close.append("</body>")  # hand
    body = "".join(body_open) + "".join(reversed(body_close))
    act = []
    for i in range(7):
        act.append(
            f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{cfg.kp[i]}" kv="{cfg.kv[i]}" '
            # No force clamp: clipping the servo's damping term while the velocity feed-forward
            # (applied separately) is unclipped would make the pair unstable.
            f'ctrlrange="{Q_MIN[i]} {Q_MAX[i]}"/>'
        )
    for side in ("l", "r"):
        act.append(
            f'<position name="act_finger_{side}" joint="finger_{side}" kp="{cfg.finger_kp}" kv="{fk}" '
            f'ctrlrange="0 {FINGER_MAX}" forcerange="{-cfg.finger_force} {cfg.finger_force}"/>'
        )
    return body, "".join(act)


class ArmController:
    """Damped least-squares IK on a kinematic copy of the model, feeding joint servos.

    The IK integrates a joint reference ``q_ref`` toward the pose target (so contacts or payloads
    never corrupt the reference) and the servos track ``q_ref`` with a velocity feed-forward that
    removes the damping lag.
    """

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, cfg: ArmConfig = ArmConfig(), control_dt: float = 0.01
    ):
        self.m, self.d, self.cfg = model, data, cfg
        self.control_dt = float(control_dt)
        self.kin = mujoco.MjData(model)
        self.jids = np.array([model.joint(n).id for n in ARM_JOINTS])
        self.qadr = model.jnt_qposadr[self.jids]
        self.dadr = model.jnt_dofadr[self.jids]
        self.fqadr = model.jnt_qposadr[[model.joint(n).id for n in FINGER_JOINTS]]
        self.fdadr = model.jnt_dofadr[[model.joint(n).id for n in FINGER_JOINTS]]
        self.act = np.array([model.actuator(f"act{i + 1}").id for i in range(7)])
        self.fact = np.array([model.actuator(f"act_finger_{s}").id for s in ("l", "r")])
        self.site = model.site("tcp").id
        self.kv = np.asarray(cfg.kv, dtype=np.float64)
        self.home = np.asarray(cfg.home_q, dtype=np.float64)
        self.lo = Q_MIN + cfg.limit_margin
        self.hi = Q_MAX - cfg.limit_margin
        self.q_ref = self.q.copy()
        self.qd_ref = np.zeros(7)
        self._target_prev: np.ndarray | None = None  # the previous tick's position target
        self._jp = np.zeros((3, model.nv))
        self._M = np.zeros((model.nv, model.nv))
        self._jr = np.zeros((3, model.nv))

    # ---------------------------------------------------------------- state
    @property
    def q(self) -> np.ndarray:
        return self.d.qpos[self.qadr].copy()

    def ee_pos(self) -> np.ndarray:
        return self.d.site_xpos[self.site].copy()

    def ee_rot(self) -> np.ndarray:
        return self.d.site_xmat[self.site].reshape(3, 3).copy()

    def ee_rot6d(self) -> np.ndarray:
        return matrix_to_rot6d(self.ee_rot())

    def ee_vel(self) -> np.ndarray:
        """Linear velocity of the TCP in the world frame."""
        v = np.zeros(6)
        mujoco.mj_objectVelocity(self.m, self.d, mujoco.mjtObj.mjOBJ_SITE, self.site, v, 0)
        return v[3:].copy()

    def gripper(self) -> float:
        """Finger opening in [0, 1] (0 = closed)."""
        return float(np.clip(self.d.qpos[self.fqadr].sum() / (2 * FINGER_MAX), 0.0, 1.0))

    # ---------------------------------------------------------------- control
    def set_joints(self, q: np.ndarray, gripper: float = 1.0) -> None:
        """Teleport the arm (reset): joints, references and servo targets."""
        q = np.clip(np.asarray(q, dtype=np.float64), self.lo, self.hi)
        self.d.qpos[self.qadr] = q
        self.d.qvel[self.dadr] = 0.0
        self.d.qpos[self.fqadr] = gripper * FINGER_MAX
        self.d.qvel[self.fdadr] = 0.0
        self.q_ref = q.copy()
        self.qd_ref = np.zeros(7)
        self._target_prev = None
        self.d.ctrl[self.act] = q
        self.d.ctrl[self.fact] = gripper * FINGER_MAX
        self.d.qfrc_applied[self.dadr] = 0.0

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (pos, R) at joint configuration ``q`` (does not touch the simulation)."""
        self.kin.qpos[:] = self.d.qpos
        self.kin.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.m, self.kin)
        return self.kin.site_xpos[self.site].copy(), self.kin.site_xmat[self.site].reshape(3, 3).copy()

    def ik_step(self, q: np.ndarray, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """One damped least-squares update of ``q`` toward the pose (pos, R)."""
        cfg = self.cfg
        p, Rc = self.fk(q)
        mujoco.mj_comPos(self.m, self.kin)
        mujoco.mj_jacSite(self.m, self.kin, self._jp, self._jr, self.site)
        J = np.vstack([self._jp[:, self.dadr], cfg.rot_weight * self._jr[:, self.dadr]])
        ep, er = pos - p, rotation_error(R, Rc)
        # Clamp the task-space error: DLS with a far (or unreachable) target otherwise takes huge
        # steps near the boundary of the workspace and folds the arm.
        ep *= min(1.0, cfg.max_pos_step / max(float(np.linalg.norm(ep)), 1e-12))
        er *= min(1.0, cfg.max_rot_step / max(float(np.linalg.norm(er)), 1e-12))
        e = np.concatenate([ep, cfg.rot_weight * er])
        JJt = J @ J.T + (cfg.ik_damping**2) * np.eye(6)
        Jpinv = J.T @ np.linalg.solve(JJt, np.eye(6))
        dq = Jpinv @ e
        # Null-space pull toward home keeps the redundant DoF away from the joint limits.
        N = np.eye(7) - Jpinv @ J
        dq += N @ (cfg.nullspace_gain * (self.home - q))
        return q + dq

    def track(self, pos: np.ndarray, R: np.ndarray, gripper: float) -> None:
        """Update the joint reference for one control tick toward the pose target."""
        q = self.q_ref.copy()
        for _ in range(self.cfg.ik_iters):
            q = np.clip(self.ik_step(q, pos, R), self.lo, self.hi)
        # Scale the whole step to the joint rate limits instead of clipping each joint on its own:
        # a per-joint clip bends the hand off the commanded Cartesian line (it left the workspace
        # by up to 0.11 m under fast corner-to-corner commands, and dipped into the table).
        step = q - self.q_ref
        step *= min(1.0, float(np.min(QD_MAX * self.control_dt / np.maximum(np.abs(step), 1e-12))))
        q_new = np.clip(self.q_ref + step, self.lo, self.hi)
        q_new = self._cap_tcp_speed(q_new, pos)
        qd_new = (q_new - self.q_ref) / self.control_dt
        qdd = (qd_new - self.qd_ref) / self.control_dt
        self.qd_ref = qd_new
        self.q_ref = q_new
        self.d.ctrl[self.act] = self.q_ref
        # Velocity feed-forward cancels the servo damping term kv * qdot at the reference speed.
        # With the inertia feed-forward M(q)·(change of the reference speed), the servos need no
        # position error to accelerate the arm, so the hand follows the reference's path.
        ff = self.kv * self.qd_ref
        if self.cfg.inertia_feedforward:
            mujoco.mj_fullM(self.m, self.d, self._M)
            ff = ff + self._M[np.ix_(self.dadr, self.dadr)] @ qdd
        self.d.qfrc_applied[self.dadr] = ff
        self.d.ctrl[self.fact] = float(np.clip(gripper, 0.0, 1.0)) * FINGER_MAX

    def _cap_tcp_speed(self, q_new: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Shorten the reference's step so the TCP moves at most ``max_tcp_speed``, turns at most
        ``max_tcp_rot_speed`` and closes on the position ``target`` (relative to the target's own
        motion since the previous tick) no faster than it can stop at it at
        ``max_tcp_close_decel``, over the control tick (a first-order scaling: the step is small)."""
        cfg = self.cfg
        h = self.control_dt
        target = np.asarray(target, dtype=np.float64)
        p0, R0 = self.fk(self.q_ref)
        p1, R1 = self.fk(q_new)
        dist = float(np.linalg.norm(p1 - p0))
        ang = float(np.arccos(np.clip((np.trace(R0.T @ R1) - 1.0) / 2.0, -1.0, 1.0)))
        scale = min(1.0, cfg.max_tcp_speed * h / max(dist, 1e-12), cfg.max_tcp_rot_speed * h / max(ang, 1e-12))
        prev, self._target_prev = self._target_prev, target.copy()
        gap = target - p0
        d = float(np.linalg.norm(gap))
        if d > 1e-9:
            u = gap / d
            toward = float(u @ (p1 - p0))  # the step's motion toward the target, m
            own = 0.0 if prev is None else float(u @ (target - prev))  # the target's, m
            ah = cfg.max_tcp_close_decel * h
            close = (-ah + np.sqrt(ah * ah + 2.0 * cfg.max_tcp_close_decel * d)) * h  # m per tick
            if toward > max(own, 0.0) + close:
                scale = min(scale, (max(own, 0.0) + close) / toward)
        if scale >= 1.0:
            return q_new
        return self.q_ref + scale * (q_new - self.q_ref)

    def track_action(self, action: np.ndarray) -> None:
        """Track a 10-D action ``[pos, rot6d, gripper]``."""
        a = np.asarray(action, dtype=np.float64)
        self.track(a[:3], rot6d_to_matrix(a[3:9]), float(a[9]))
