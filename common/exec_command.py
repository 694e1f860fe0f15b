"""Command generation: from the plan to a command the robot may be sent.

Pure functions on arrays: :func:`limit` (the per-axis tracking law under the acceleration,
velocity and workspace-braking bounds), :func:`limit_rotation` (the orientation's turn rate),
:func:`limit_tilt` (the tool axis's cone around straight down),
:func:`orthonormal_rot6d` and :func:`initial_command`.
:class:`CommandStream` holds what was commanded (position, velocity, acceleration, when) and
makes the next command from the plan, or the braking one after a fault.

They run every tick: the arithmetic on 3-vectors is written on plain floats (several times
faster than numpy at that size). Not thread-safe by itself: the executor holds its lock.
"""

from __future__ import annotations

import math

import numpy as np

from common.exec_config import ExecutorConfig
from common.exec_plan import CommittedPlan
from common.exec_types import (
    FLAG_CLAMP_ACC,
    FLAG_CLAMP_ROT,
    FLAG_CLAMP_TILT,
    FLAG_CLAMP_GRIPPER,
    FLAG_CLAMP_VEL,
    FLAG_CLAMP_WORKSPACE,
    FLAG_NO_PLAN,
    FLAG_NONFINITE,
    FLAG_ROT_FALLBACK,
    FLAG_STARVING,
)
from common.robot import ACTION_DIM
from common.trajectory import command_pva


def orthonormal_rot6d(r6: np.ndarray) -> tuple[np.ndarray, bool]:
    """Gram-Schmidt a rot6d; (result, ok). Not ok for non-finite or (nearly) degenerate input.

    Same construction as ``common.geometry.rot6d_to_matrix`` (normalize the first column, remove
    its component from the second, normalize), written on floats because it runs every tick.
    """
    r6 = np.asarray(r6, dtype=np.float64)
    if r6.shape != (6,):
        return r6, False
    x0, x1, x2, y0, y1, y2 = (float(c) for c in r6)
    n1 = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if not (math.isfinite(n1) and n1 >= 1e-6) or not all(math.isfinite(c) for c in (y0, y1, y2)):
        return r6, False
    x0, x1, x2 = x0 / n1, x1 / n1, x2 / n1
    d = x0 * y0 + x1 * y1 + x2 * y2
    z0, z1, z2 = y0 - d * x0, y1 - d * x1, y2 - d * x2
    n2 = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    if n2 < 1e-6 * max(1.0, math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)):
        return r6, False
    return np.array([x0, x1, x2, z0 / n2, z1 / n2, z2 / n2]), True


def _rot(r6: np.ndarray) -> np.ndarray:
    """The rotation matrix of an orthonormal rot6d (its columns x, y, x × y)."""
    x, y = r6[0:3], r6[3:6]
    return np.column_stack((x, y, np.cross(x, y)))


def limit_rotation(r_prev: np.ndarray, r_want: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
    """Turn from the orthonormal rot6d ``r_prev`` toward ``r_want`` by at most ``max_angle`` rad
    (along the shortest arc); returns (rot6d, clamped). A forged or jumping orientation would
    otherwise make the arm swing its hand around the wrist as fast as the joints allow."""
    Rp, Rw = _rot(r_prev), _rot(r_want)
    Rrel = Rp.T @ Rw
    c = min(max((Rrel[0, 0] + Rrel[1, 1] + Rrel[2, 2] - 1.0) * 0.5, -1.0), 1.0)
    angle = math.acos(c)
    if angle <= max_angle:
        return r_want, False
    axis = np.array([Rrel[2, 1] - Rrel[1, 2], Rrel[0, 2] - Rrel[2, 0], Rrel[1, 0] - Rrel[0, 1]])
    n = float(np.linalg.norm(axis))
    if n < 1e-9:  # a half turn: no unique arc; any axis orthogonal to the turn's plane, here the
        # eigenvector of Rrel with eigenvalue 1 (the column of Rrel + I with the largest norm)
        M = Rrel + np.eye(3)
        axis = M[:, int(np.argmax(np.linalg.norm(M, axis=0)))]
        n = float(np.linalg.norm(axis))
    k = axis / n
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    step = np.eye(3) + math.sin(max_angle) * K + (1.0 - math.cos(max_angle)) * (K @ K)
    R = Rp @ step
    return np.concatenate((R[:, 0], R[:, 1])), True


def tilt(r6: np.ndarray) -> float:
    """Angle (rad) between the tool axis of the orthonormal rot6d ``r6`` (its third column) and
    world -z."""
    x, y = r6[0:3], r6[3:6]
    z_z = x[0] * y[1] - x[1] * y[0]  # the z component of x × y
    return math.acos(min(max(-z_z, -1.0), 1.0))


def limit_tilt(r6: np.ndarray, max_tilt: float) -> tuple[np.ndarray, bool]:
    """The orthonormal rot6d ``r6`` turned (about the horizontal axis that tips its tool axis
    straight toward -z) until its tool axis lies within ``max_tilt`` rad of -z; (rot6d, clamped)."""
    over = tilt(r6) - max_tilt
    if over <= 0.0:
        return r6, False
    R = _rot(r6)
    axis = np.cross(R[:, 2], (0.0, 0.0, -1.0))
    n = float(np.linalg.norm(axis))
    if n < 1e-9:  # pointing straight up: every horizontal axis tips it down; take the tool x
        axis = np.array([R[0, 0], R[1, 0], 0.0])
        n = float(np.linalg.norm(axis))
        if n < 1e-9:
            axis, n = np.array([1.0, 0.0, 0.0]), 1.0
    k = axis / n
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    turn = np.eye(3) + math.sin(over) * K + (1.0 - math.cos(over)) * (K @ K)
    R = turn @ R
    return np.concatenate((R[:, 0], R[:, 1])), True


def initial_command(action: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The start hold at a measured pose (10,): position clipped into the box, rot6d made
    orthonormal (the identity if degenerate), gripper clipped to [0, 1]."""
    a = np.asarray(action, dtype=np.float64).copy()
    if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
        raise ValueError("robot: read_state() returned a non-finite or wrongly shaped state")
    a[0:3] = np.clip(a[0:3], lo, hi)
    r6, ok = orthonormal_rot6d(a[3:9])
    a[3:9] = r6 if ok else np.array([1.0, 0, 0, 0, 1.0, 0])
    a[9] = min(max(a[9], 0.0), 1.0)
    return a


def limit(
    p0: np.ndarray,
    v0: np.ndarray,
    p_des: np.ndarray | None,
    anchor: np.ndarray | None,
    dt: float,
    lo: np.ndarray,
    hi: np.ndarray,
    v_max: float,
    a_max: float,
    a_face: float | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Next commanded position under the per-axis limits; returns (p, v, flags).

    ``p0``, ``v0``: the previous command's position and velocity; ``p_des`` the plan now,
    ``anchor`` the plan at the previous command's tick, ``dt`` the time since the previous
    command (s; the control period on the stepped clock, the real time on the realtime clock).
    The command moves as p = p0 + v·dt. Tracking law: feed forward the plan's own motion
    (p_des - anchor) and close the previous error (p0 - anchor) no faster than a braking curve
    allows, so a command on the plan stays exactly on it and a jump is approached without
    overshoot. Hard bounds, per axis: |v - v0| <= a_max·dt, |v| <= v_max, and a braking envelope
    at each face of the box [lo, hi] (v·dt + v²/(2·a_face) <= distance to the face), which keeps a
    stop inside the box always possible whatever the later periods are, so the box is never left
    and no face forces a deceleration above a_face. ``a_face`` (at most a_max; None: a_max) is
    gentler than a_max so that a real arm, which lags its commands, also stops inside the box.
    ``p_des`` None brakes to a hold.
    """
    h = dt
    a = a_max
    af = a if a_face is None else min(a_face, a)
    afh = af * h
    afh2 = afh * afh
    vm = v_max
    ah = a * h
    ah2 = ah * ah
    flags = 0
    p_out = [0.0, 0.0, 0.0]
    v_out = [0.0, 0.0, 0.0]
    for i in range(3):
        q0 = float(p0[i])
        w0 = float(v0[i])
        lo_i = float(lo[i])
        hi_i = float(hi[i])
        if p_des is None:
            v_want = 0.0
        else:
            anc = float(anchor[i])
            v_plan = min(max((float(p_des[i]) - anc) / h, -vm), vm)
            gap = anc - q0
            dist = abs(gap)
            corr = min(dist / h, -ah + math.sqrt(ah2 + 2.0 * a * dist))
            v_want = v_plan + (corr if gap >= 0.0 else -corr)
        brake_hi = -afh + math.sqrt(afh2 + 2.0 * af * max(hi_i - q0, 0.0))
        brake_lo = -afh + math.sqrt(afh2 + 2.0 * af * max(q0 - lo_i, 0.0))
        lo_b = max(w0 - ah, -vm, -brake_lo)
        hi_b = min(w0 + ah, vm, brake_hi)
        if lo_b > hi_b:  # only reachable from an infeasible start: favour the box
            lo_b, hi_b = -brake_lo, brake_hi
        v = min(max(v_want, lo_b), hi_b)
        if p_des is not None and abs(v - v_want) > 1e-12:
            on_acc = abs(v - (w0 - ah)) < 1e-12 or abs(v - (w0 + ah)) < 1e-12
            flags |= FLAG_CLAMP_ACC if on_acc else FLAG_CLAMP_VEL
        q = min(max(q0 + v * h, lo_i), hi_i)
        p_out[i] = q
        v_out[i] = (q - q0) / h
    return np.array(p_out), np.array(v_out), flags


class CommandStream:
    """The commands of one episode: the last one, its velocity and acceleration, and when.

    ``counters``: the executor's counter dict (``starvation_events``, ``starvation_ticks``).
    """

    def __init__(self, cfg: ExecutorConfig, counters: dict[str, int]) -> None:
        self._counters = counters
        self._R = cfg.ticks_per_step
        self._step_h = 1.0 / self._R  # one tick in step time
        # the commands keep face_margin inside the box (the arm's own path error)
        self._lo = np.asarray(cfg.workspace_lo, dtype=np.float64) + cfg.face_margin
        self._hi = np.asarray(cfg.workspace_hi, dtype=np.float64) - cfg.face_margin
        self._v_max = cfg.v_max
        self._a_max = cfg.a_max
        self._a_face = cfg.a_face
        self._w_max = cfg.w_max
        self._max_tilt = cfg.max_tilt
        self._step_s = (1.0 / cfg.control_hz) * self._R  # s per step: the unit of step-time rates
        self.cmd: np.ndarray | None = None  # last command (10,)
        self.v = np.zeros(3)  # its velocity, m/s
        self.a = np.zeros(3)  # its acceleration, m/s^2
        self.chunk = -1  # the request id of the chunk that produced it (-1: hold)
        self.starving = False
        self.n_prev = -1  # tick of the previous command (-1: the start hold)
        self.tau_prev: float | None = None  # the plan time it was made for (None: the start hold)
        self.t_prev = 0.0  # clock time of the previous command, s since the episode start
        self.t_sent = 0.0  # realtime: when the previous command was handed to the driver
        self.p_sent: np.ndarray | None = None  # and its position

    def initial(self, pose: np.ndarray) -> np.ndarray:
        """The start hold for a measured pose (:func:`initial_command` in this box)."""
        return initial_command(pose, self._lo, self._hi)

    def start(self, cmd: np.ndarray, t: float) -> None:
        """The start hold ``cmd``, at rest, at clock time ``t``."""
        self.cmd = cmd
        self.t_prev = self.t_sent = t
        self.p_sent = cmd[0:3].copy()

    def _turn(self, r_prev: np.ndarray, r_want: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
        """:func:`limit_rotation`, on a turn that never leaves the tilt cone (nor tilts more than
        ``r_prev`` does, for a start pose outside it). The shortest arc between two orientations
        inside the cone can bulge out of it; then the turn is half a step along the arc and the
        least tip back: each part at most half a step (the tilt moves no faster than the turn),
        so the turn rate still holds."""
        rot, turned = limit_rotation(r_prev, r_want, max_angle)
        if not turned or self._max_tilt is None:
            return rot, turned
        bound = max(self._max_tilt, tilt(r_prev))
        if tilt(rot) <= bound:
            return rot, True
        half, _ = limit_rotation(r_prev, r_want, 0.5 * max_angle)
        return limit_tilt(half, bound)[0], True

    def next(
        self, plan: CommittedPlan, tau: float, n: int, t_cmd: float, dt: float, real_time: bool = False
    ) -> tuple[np.ndarray, int, int]:
        """(command, flags, chunk) for tick ``n`` at clock time ``t_cmd``, ``dt`` s after the
        previous command, from the plan at step time ``tau``. ``real_time``: ``tau`` is the step
        time of ``t_cmd`` itself (the realtime clock), not of the tick, and the plan's own motion
        since the previous command is taken over the plan time between the two commands."""
        flags = 0
        prev = self.cmd
        p0 = prev[0:3]
        v0 = self.v
        lo, hi = self._lo, self._hi
        k_back = n - self.n_prev if self.n_prev >= 0 else 1  # ticks since the last command
        back = None if k_back == 1 else k_back / self._R
        if real_time and self.tau_prev is not None:
            back = max(tau - self.tau_prev, 1e-9)
            k_back = back * self._R
        step_h = self._step_h
        target, chunk, prv = plan.value_and_previous(tau, step_h if back is None else back)
        anchor = None
        if target is not None and not np.all(np.isfinite(target)):
            flags |= FLAG_NONFINITE
            target = None
        if target is None:
            if plan.ever_committed and not plan.ahead(tau):
                flags |= FLAG_STARVING
                self._counters["starvation_ticks"] += 1
                if not self.starving:
                    self.starving = True
                    self._counters["starvation_events"] += 1
            else:
                flags |= FLAG_NO_PLAN
            chunk = -1
            p_des = None
            rot = prev[3:9]
            grip = prev[9]
        else:
            self.starving = False
            p_des = np.asarray(target[0:3], dtype=np.float64)
            clipped = np.clip(p_des, lo, hi)
            if np.any(clipped != p_des):
                flags |= FLAG_CLAMP_WORKSPACE
            p_des = clipped
            # where the plan was at the previous command's tick (its own motion since); ahead of
            # the plan's start, extrapolate back from its next tick
            if prv is None:
                prv, _ = plan.value(tau - (step_h if back is None else back))
            if prv is not None and np.all(np.isfinite(prv[0:3])):
                anchor = np.clip(prv[0:3], lo, hi)
            else:
                nxt, _ = plan.value(tau + step_h)
                if nxt is not None and np.all(np.isfinite(nxt[0:3])):
                    nxt_c = np.clip(nxt[0:3], lo, hi)
                    anchor = 2.0 * p_des - nxt_c if back is None else p_des + k_back * (p_des - nxt_c)
                else:
                    anchor = p_des
            rot, ok = orthonormal_rot6d(target[3:9])
            if not ok:
                flags |= FLAG_ROT_FALLBACK
                rot = prev[3:9]
            else:
                if self._max_tilt is not None:
                    rot, tipped = limit_tilt(rot, self._max_tilt)
                    if tipped:
                        flags |= FLAG_CLAMP_TILT
                rot, turned = self._turn(prev[3:9], rot, self._w_max * dt)
                if turned:
                    flags |= FLAG_CLAMP_ROT
            grip = float(target[9])
            if not 0.0 <= grip <= 1.0:
                flags |= FLAG_CLAMP_GRIPPER
                grip = min(max(grip, 0.0), 1.0)
        p, v, f3 = limit(p0, v0, p_des, anchor, dt, lo, hi, self._v_max, self._a_max, self._a_face)
        flags |= f3
        cmd = np.empty(ACTION_DIM)
        cmd[0:3] = p
        cmd[3:9] = rot
        cmd[9] = grip
        if not np.all(np.isfinite(cmd)):  # belt and braces: never hand NaN to the robot
            flags |= FLAG_NONFINITE
            cmd = prev.copy()
            v = np.zeros(3)
        self.a = (v - v0) / dt
        self.v = v
        self.cmd = cmd
        self.chunk = chunk
        self.n_prev = n
        self.tau_prev = tau
        self.t_prev = t_cmd
        return cmd, flags, chunk

    def brake(self, n: int, t_cmd: float, dt: float) -> np.ndarray:
        """The command for tick ``n`` of the stop after a fault: brake to rest within the limits,
        from the command stream alone (orientation and gripper held)."""
        v0 = self.v
        p, v, _ = limit(self.cmd[0:3], v0, None, None, dt, self._lo, self._hi, self._v_max, self._a_max, self._a_face)
        cmd = self.cmd.copy()
        cmd[0:3] = p
        self.a = (v - v0) / dt
        self.v = v
        self.cmd = cmd
        self.n_prev = n
        self.tau_prev = None
        self.t_prev = t_cmd
        self.chunk = -1
        return cmd

    def lead_to(self, t_send: float) -> np.ndarray:
        """Realtime: the last command's position (3,), carried along its velocity from when it
        was computed to ``t_send``, when it leaves (kept in the box); the stream's command takes
        it. A command computed for one instant and sent at a jittered later one has the jitter as
        jerk. Its velocity over the real interval is the one the limits allowed."""
        lead = t_send - self.t_prev
        if lead > 0.0:
            cmd = self.cmd.copy()
            cmd[0:3] = np.minimum(np.maximum(cmd[0:3] + self.v * lead, self._lo), self._hi)
            self.cmd = cmd
        return self.cmd[0:3]

    def sent(self, t_send: float, cmd: np.ndarray) -> None:
        """Realtime: ``cmd`` left at ``t_send``. Over a longer interval than the limits used (a
        delay between computing and sending), the stream's velocity is what it moved over it, and
        the next command is limited over the time since this instant."""
        dt_true = t_send - self.t_sent
        if self.p_sent is not None and dt_true > 0 and t_send > self.t_prev:
            v_prev = self.v - self.a * (self.t_prev - self.t_sent)
            self.v = (cmd[0:3] - self.p_sent) / dt_true
            self.a = (self.v - v_prev) / dt_true
        if self.tau_prev is not None and t_send > self.t_prev:
            # the command was carried along the plan to t_send (lead_to), so it is the plan at
            # t_send's plan time: the next tick's anchor. Left at the computing time, the lead
            # reads as a tracking error each tick, and closing it tripped the acceleration bound
            self.tau_prev += (t_send - self.t_prev) / self._step_s
        self.t_prev = self.t_sent = t_send
        self.p_sent = cmd[0:3].copy()

    def pva(self) -> np.ndarray:
        """(3, 10) the command stream's state in step time (the hold before the first chunk)."""
        if self.cmd is None:
            return np.zeros((3, ACTION_DIM))
        return command_pva(self.cmd, self.cmd[0:3], self.v, self.a, self._step_s)
