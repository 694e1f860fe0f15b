"""Scripted demonstrators: 10 Hz end-effector action sequences with human-like variation.

Every task describes itself to the expert as a list of pick-and-place *jobs* (see
:class:`Job`): which body to grasp, where its origin must end up, how high to carry it. The expert
turns jobs into motion phases and expands each phase into 10 Hz actions only when the phase
starts, from the simulator's current state (so grasp offsets and slips are corrected like a
person watching the scene would).

Styles:
- ``scripted``: minimum-jerk segments; per-episode speed, per-segment jitter, curved transport
  paths with a random side (left/right bulge), random pre-grasp height, short random pauses and,
  for symmetric objects, a random choice among equivalent grasp yaws (so the data is multimodal).
- ``keyboard``: keyboard teleoperation: one axis at a time at constant speed, with stops between
  key presses (long axis-aligned piecewise paths, for the long-range study).

Correcting from where it is: :meth:`Expert.act` takes the action that was actually executed last
(``current``). When it differs from the plan (a perturbed collection, see
:class:`PositionNoise`), the returned action is the correction from there: the remaining part of
the current phase, re-planned from the current position as a smooth return onto the phase's path
(each step keeps ``recover_keep`` of the offset, the return itself at most ``return_speed``), then
the path to the phase's target. Object-relative targets (the place point) are taken from the
actual hand position. With ``current`` equal to the previous action (or omitted) the actions are
exactly the clean plan. Only the position is corrected; rotation and gripper follow the plan.

Action layout (COMMON): ``[pos(3), rot6d(6), gripper(1)]``; the action at step k is the target
for step k. The simulator reaches it by linear interpolation from the previous action over the
10 control ticks of the step (see :func:`rollout`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import axis_angle_to_matrix, matrix_to_rot6d, rotation_error
from services.robot_sim.arm import yaw_down

DT = 0.1
NOISE_CLEARANCE = 0.04  # m: a carried body this close above its support is not perturbed
STYLES = ("scripted", "keyboard")


@dataclass
class Job:
    """One grasp-carry-release of a task, in world coordinates."""

    body: str  # body to grasp (its origin is what ``place`` positions)
    grasp_dz: float  # TCP height above the body origin when grasping
    place: np.ndarray  # body-origin position at release (3,)
    sym: float | None = np.pi / 2  # yaw symmetry period of the grasp; None: any yaw (round objects)
    lift: tuple[float, float] = (0.11, 0.16)  # TCP carry height range
    pre_place: float = 0.04  # TCP height above the release point before the final descent
    carry_speed: float = 1.0  # scale on the carry speed (cup of tea: slower)
    descend_speed: float = 0.45  # scale on speed for the final descents
    max_accel: float = 1.0  # m/s^2 peak acceleration of a carry segment
    arc: tuple[float, float] = (0.02, 0.08)  # lateral bulge of the carry path, m
    # how far above its release point the carried body first meets the support (a socket's
    # walls): perturbed collection keeps the noise off from NOISE_CLEARANCE above that, because
    # a push down onto a socket's top jams the body and it slides up in the fingers
    contact_above_place: float = 0.0


@dataclass(frozen=True)
class ExpertConfig:
    speed: tuple[float, float] = (0.16, 0.26)  # per-episode mean segment speed, m/s
    speed_jitter: float = 0.15  # relative per-segment speed noise
    rot_speed: float = 1.2  # rad/s average for reorientation
    pause_prob: float = 0.3
    pause_steps: tuple[int, int] = (1, 4)
    pregrasp: tuple[float, float] = (0.06, 0.11)  # height above the grasp point
    grip_steps: tuple[int, int] = (3, 5)
    settle_steps: tuple[int, int] = (2, 4)
    retreat: tuple[float, float] = (0.06, 0.10)
    key_speed: tuple[float, float] = (0.12, 0.16)  # keyboard: constant speed per key press, m/s
    key_stop: tuple[int, int] = (1, 4)  # keyboard: steps between key presses
    key_travel: tuple[float, float] = (0.12, 0.16)  # keyboard: travel height
    v_max: float = 0.5  # per-axis speed bound of any planned segment (executor limit: 0.6 m/s)
    a_max: float = 2.5  # per-axis acceleration bound at 10 Hz (executor limit: 3 m/s^2)
    recover_keep: float = 0.5  # share of a position offset from the plan kept after one corrective step
    return_speed: float = 0.3  # m/s: largest speed of the return onto the plan (on top of the plan's)
    #: insertions (a job with ``contact_above_place``): the share of episodes whose first try
    #: misses the hole on purpose, set down this far off its centre (m, uniform, any direction),
    #: pressed onto the socket's top, lifted and re-centred: the data then shows what to do after
    #: a jam. 0: every insertion goes straight in (the clean expert)
    insert_miss_prob: float = 0.0
    insert_miss: tuple[float, float] = (0.004, 0.012)
    insert_press: float = 0.003  # m below first contact the missed try presses to
    insert_backoff: float = 0.012  # m the hand lifts after the missed try, before re-centring
    #: insertions: the fine noise of a perturbed collection (``rollout``'s ``fine_noise``) is
    #: allowed on the carry to the socket and the descent onto it, down to this far above first
    #: contact
    fine_margin: float = 0.01
    #: steps the expert holds still where it closes on a body and above where it sets one down,
    #: before the close and before the final descent. A policy's timing is off by a step or two;
    #: with a dwell in the data a close or descent that comes early still starts at rest
    #: (no random draw: the episodes of a seed are otherwise the same). 0: no dwell
    dwell: int = 0


def minjerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


class Expert:
    """Produces the action for each 10 Hz step of one episode of ``sim``'s task."""

    def __init__(self, sim, seed: int, style: str = "scripted", cfg: ExpertConfig = ExpertConfig()):
        if style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {style!r}")
        self.sim, self.style, self.cfg = sim, style, cfg
        self.rng = np.random.default_rng(seed)
        st = sim.read_state()
        self.pos = np.asarray(st.ee_pos, float).copy()
        self.R = sim.arm.ee_rot()
        self.g = float(round(st.gripper))
        self.speed = self.rng.uniform(*cfg.speed)
        self.queue: list = []  # pending actions (10,): the plan
        self.quiet: list = []  # per pending action: no perturbation there (grasp, release, final descents)
        self.fine: list = []  # per pending action: fine (millimetre) noise allowed there (insertions)
        self.phases = self._plan_phases(sim.task.expert_jobs())
        self.finished = False
        self.hand: np.ndarray | None = None  # actual commanded position, when act() is told it
        self.nominal: np.ndarray | None = None  # the plan's action for the last step handed out
        self.deviation = np.zeros(3)  # position offset from the plan the last correction started from
        self.last_quiet = False
        self.last_fine = False

    # ------------------------------------------------------------------ public
    def act(self, current: np.ndarray | None = None) -> np.ndarray | None:
        """Next action, or None when the demonstration is over.

        ``current``: the action executed at the previous step (10,), i.e. where the hand is being
        held now. If its position is off the plan, the action returned is the correction from there
        (see the module doc); omitted, or equal to the previous action, it is the plan's.
        """
        if current is not None:
            self.hand = np.asarray(current, float)[:3].copy()
        while not self.queue:
            if not self.phases:
                self.finished = True
                return None
            phase = self.phases.pop(0)
            phase()
        a = self.queue.pop(0)
        self.last_quiet = self.quiet.pop(0)
        self.last_fine = self.fine.pop(0)
        prev_nominal, self.nominal = self.nominal, a
        self.deviation = np.zeros(3)
        if self.hand is None or prev_nominal is None:
            return a
        d = self.hand - prev_nominal[:3]
        if not np.any(d):
            return a
        self.deviation = d
        return self.correction(a, d)

    def correction(self, planned: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The plan's action ``planned`` for a hand ``d`` (3,) off the plan's previous position: keep
        ``recover_keep`` of the offset, returning at most ``return_speed`` per step."""
        cfg = self.cfg
        ret = (1.0 - cfg.recover_keep) * d
        n, cap = float(np.linalg.norm(ret)), cfg.return_speed * DT
        if n > cap:
            ret *= cap / n
        out = np.array(planned, float)
        out[:3] += d - ret
        return out

    def perturbable(self, lookahead: int = 3) -> bool:
        """Whether the step just handed out and the next ``lookahead`` planned ones may be perturbed
        (not a grasp, a release, their settling pauses or a final descent onto them)."""
        return not self.last_quiet and not any(self.quiet[:lookahead])

    def fine_perturbable(self, lookahead: int = 3) -> bool:
        """Whether fine noise may push the step just handed out and the next ``lookahead`` ones:
        an insertion's carry and descent, down to ``fine_margin`` above first contact. Strict at a
        phase's end (fewer than ``lookahead`` planned), so the noise is gone before the peg
        reaches the socket."""
        return self.last_fine and len(self.fine) >= lookahead and all(self.fine[:lookahead])

    # ------------------------------------------------------------------ primitives
    def _emit(self, pos, R, g, quiet: bool = False, fine: bool = False) -> None:
        self.pos, self.R, self.g = np.asarray(pos, float), np.asarray(R, float), float(g)
        self.queue.append(np.concatenate([self.pos, matrix_to_rot6d(self.R), [self.g]]))
        self.quiet.append(bool(quiet))
        self.fine.append(bool(fine))

    def _seg_speed(self, scale: float = 1.0) -> float:
        j = self.cfg.speed_jitter
        return self.speed * scale * float(self.rng.uniform(1 - j, 1 + j))

    def _move(
        self,
        target,
        R1=None,
        speed: float = 1.0,
        arc: float = 0.0,
        max_accel: float = 2.0,
        min_steps: int = 3,
        quiet: bool = False,
        quiet_below: float = -np.inf,
        fine_above: float = np.inf,
    ) -> None:
        """Minimum-jerk move to ``target`` (optionally reorienting), with an optional lateral bulge.
        Its steps are not to be perturbed if ``quiet``, or where the path is below ``quiet_below``;
        fine noise may push them where the path is above ``fine_above``."""
        p0, R0 = self.pos.copy(), self.R.copy()
        p1 = np.asarray(target, float)
        R1 = R0 if R1 is None else R1
        w = rotation_error(R1, R0)
        dist = float(np.linalg.norm(p1 - p0))
        v = self._seg_speed(speed)
        # Min-jerk peak acceleration is 5.77 d / T^2; peak speed 1.875 d / T.
        T = max(
            dist / max(v, 1e-3),
            np.sqrt(5.77 * dist / max_accel),
            float(np.linalg.norm(w)) / self.cfg.rot_speed,
            min_steps * DT,
        )
        n = int(np.ceil(T / DT))
        d = p1 - p0
        side = np.array([-d[1], d[0], 0.0])
        side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.zeros(3)
        while True:
            # Stretch the segment until the sampled path keeps inside the executor's limits.
            s = minjerk(np.arange(0, n + 1) / n)[:, None]
            path = p0 + s * d + np.sin(np.pi * s) * arc * side
            v = np.diff(path, axis=0) / DT
            a = np.diff(np.vstack([np.zeros((1, 3)), v, np.zeros((1, 3))]), axis=0) / DT
            if np.abs(v).max() <= self.cfg.v_max and np.abs(a).max() <= self.cfg.a_max:
                break
            n += 1
        for k in range(1, n + 1):
            self._emit(
                path[k],
                axis_angle_to_matrix(float(s[k, 0]) * w) @ R0,
                self.g,
                quiet or path[k][2] < quiet_below,
                bool(path[k][2] > fine_above),
            )

    def _grip(self, g1: float) -> None:
        n = int(self.rng.integers(self.cfg.grip_steps[0], self.cfg.grip_steps[1] + 1))
        g0 = self.g
        for k in range(1, n + 1):
            self._emit(self.pos, self.R, g0 + (g1 - g0) * float(minjerk(np.array(k / n))), quiet=True)

    def _hold(self, n: int, quiet: bool = False) -> None:
        for _ in range(n):
            self._emit(self.pos, self.R, self.g, quiet)

    def _pause(self, lo: int, hi: int, quiet: bool = False) -> None:
        self._hold(int(self.rng.integers(lo, hi + 1)), quiet)

    def _maybe_pause(self) -> None:
        if self.rng.random() < self.cfg.pause_prob:
            self._pause(*self.cfg.pause_steps)

    def _key_move(self, target, speed: float) -> None:
        """Keyboard: constant speed, one axis at a time in the given order, stops in between."""
        target = np.asarray(target, float)
        for ax in self._axis_order:
            delta = target[ax] - self.pos[ax]
            if abs(delta) < 1e-4:
                continue
            n = int(np.ceil(abs(delta) / (speed * DT)))
            p0 = self.pos.copy()
            for k in range(1, n + 1):
                p = p0.copy()
                p[ax] = p0[ax] + delta * min(1.0, k * speed * DT / abs(delta))
                self._emit(p, self.R, self.g)
            self._pause(*self.cfg.key_stop)

    def _key_rotate(self, R1) -> None:
        """Keyboard: rotate at a constant rate in place."""
        w = rotation_error(R1, self.R)
        ang = float(np.linalg.norm(w))
        if ang < 1e-3:
            return
        n = int(np.ceil(ang / (0.8 * self.cfg.rot_speed * DT)))
        R0 = self.R.copy()
        for k in range(1, n + 1):
            self._emit(self.pos, axis_angle_to_matrix((k / n) * w) @ R0, self.g)
        self._pause(*self.cfg.key_stop)

    # ------------------------------------------------------------------ planning
    def _grasp_R(self, job: Job) -> np.ndarray:
        task = self.sim.task
        _, Rb = task.body_pose(job.body)
        if job.sym is None:
            return yaw_down(yaw_of(self.R))
        base = yaw_of(Rb)
        cands = [base + k * job.sym for k in range(-4, 5)]
        cands = [c for c in cands if abs(c) <= 1.25]
        if self.style == "keyboard":
            yaw = min(cands, key=abs)
        else:
            # Mostly the nearest equivalent grasp, sometimes another one: a second mode.
            cands.sort(key=abs)
            yaw = cands[0] if (len(cands) == 1 or self.rng.random() < 0.7) else cands[1]
        return yaw_down(yaw)

    def _plan_phases(self, jobs: list[Job]) -> list:
        phases = []
        for job in jobs:
            phases += self._job_phases(job)
        return phases

    def _job_phases(self, job: Job) -> list:
        cfg, rng, task = self.cfg, self.rng, self.sim.task
        st: dict = {}
        lift = float(rng.uniform(*job.lift))

        def grasp_point():
            p, _ = task.body_pose(job.body)
            return np.array([p[0], p[1], p[2] + job.grasp_dz])

        def place_point():
            # Correct for where the body actually sits in the hand now (the actual hand position
            # when known: after a perturbation it is not the plan's).
            p, _ = task.body_pose(job.body)
            off = (self.pos if self.hand is None else self.hand) - p
            return np.asarray(job.place, float) + off

        if self.style == "keyboard":
            self._axis_order = [0, 1, 2] if rng.random() < 0.5 else [1, 0, 2]
            travel = float(rng.uniform(*cfg.key_travel))
            spd = float(rng.uniform(*cfg.key_speed))

            def k_approach():
                g = grasp_point()
                if self.pos[2] < travel:
                    self._key_move([self.pos[0], self.pos[1], travel], spd)
                self._key_move([g[0], g[1], self.pos[2]], spd)
                self._key_rotate(self._grasp_R(job))
                self._key_move(g, 0.6 * spd)
                st["R"] = self.R.copy()

            def k_grasp():
                self._grip(0.0)
                self._pause(*cfg.settle_steps)
                self._key_move([self.pos[0], self.pos[1], travel], spd)

            def k_carry():
                pp = place_point()
                self._key_move([pp[0], self.pos[1], self.pos[2]], spd)
                self._key_move([self.pos[0], pp[1], self.pos[2]], spd)

            def k_place():
                pp = place_point()
                self._key_move([self.pos[0], self.pos[1], pp[2]], 0.5 * spd)
                self._grip(1.0)
                self._pause(*cfg.settle_steps)
                self._key_move([self.pos[0], self.pos[1], self.pos[2] + rng.uniform(*cfg.retreat)], spd)

            return [k_approach, k_grasp, k_carry, k_place]

        def approach():
            g = grasp_point()
            R1 = self._grasp_R(job)
            h = float(rng.uniform(*cfg.pregrasp))
            self._move(g + [0, 0, h], R1, arc=float(rng.uniform(-0.03, 0.03)))
            self._maybe_pause()
            self._move(grasp_point(), R1, speed=job.descend_speed, quiet=True)
            self._hold(cfg.dwell, quiet=True)

        def grasp():
            self._grip(0.0)
            self._pause(*cfg.settle_steps, quiet=True)
            p = self.pos.copy()
            # Not perturbed until the body is clear of the table: a push down there makes it slip.
            self._move([p[0], p[1], lift], speed=0.8, max_accel=job.max_accel, quiet_below=p[2] + NOISE_CLEARANCE)

        def fine_above(pp) -> float:  # insertions only: where the fine noise of the descent ends
            return pp[2] + job.contact_above_place + cfg.fine_margin if job.contact_above_place > 0 else np.inf

        def carry():
            pp = place_point()
            side = 1.0 if rng.random() < 0.5 else -1.0
            arc = side * float(rng.uniform(*job.arc))
            self._move(
                [pp[0], pp[1], max(lift, pp[2] + job.pre_place)],
                speed=job.carry_speed,
                arc=arc,
                max_accel=job.max_accel,
                fine_above=fine_above(pp),  # so the fine noise is fully in when the descent starts
            )
            self._maybe_pause()

        miss = None
        # (no draw at all when off: the clean expert's random stream stays as it was)
        if job.contact_above_place > 0 and cfg.insert_miss_prob > 0 and rng.random() < cfg.insert_miss_prob:
            ang = float(rng.uniform(0.0, 2.0 * np.pi))
            miss = float(rng.uniform(*cfg.insert_miss)) * np.array([np.cos(ang), np.sin(ang), 0.0])

        def pre_place(pp):
            self._move(
                [pp[0], pp[1], pp[2] + job.pre_place],
                speed=job.descend_speed,
                max_accel=job.max_accel,
                quiet_below=pp[2] + job.contact_above_place + NOISE_CLEARANCE,
                fine_above=fine_above(pp),
            )

        def missed_try():
            # descend off the hole's centre onto the socket's top, press, lift a little
            pp = place_point() + miss
            pre_place(pp)
            touch = pp + [0.0, 0.0, job.contact_above_place - cfg.insert_press]
            self._move(touch, speed=job.descend_speed * 0.7, max_accel=job.max_accel, quiet=True)
            self._pause(1, 3, quiet=True)
            self._move(self.pos + [0, 0, cfg.insert_press + cfg.insert_backoff], speed=0.5, quiet=True)

        def place():
            pp = place_point()  # once, from the current grasp: later self.pos is the plan, not the state
            if miss is None:
                pre_place(pp)
            else:  # after the missed try: re-centre at the height it lifted to, from the true grasp
                self._move([pp[0], pp[1], self.pos[2]], speed=0.5, max_accel=job.max_accel, quiet=True)
            self._hold(cfg.dwell, quiet=True)
            self._move(
                pp, speed=job.descend_speed * 0.7, max_accel=job.max_accel, quiet=True, fine_above=fine_above(pp)
            )
            self._pause(1, 2, quiet=True)
            self._grip(1.0)
            self._pause(*cfg.settle_steps, quiet=True)
            self._move(self.pos + [0, 0, rng.uniform(*cfg.retreat)], speed=0.7, quiet=True)

        return [approach, grasp, carry] + ([missed_try] if miss is not None else []) + [place]


def execute_step(sim, prev: np.ndarray, a: np.ndarray, ticks: int) -> None:
    """Run one 10 Hz step: reach action ``a`` from ``prev`` by linear interpolation over ``ticks``
    control ticks (how demonstrations are recorded, and how the in-process checks replay them)."""
    for j in range(1, ticks + 1):
        sim.command(prev + (j / ticks) * (a - prev))
        sim.advance()


class PositionNoise:
    """Smooth position noise for collecting demonstrations with recoveries (DART-style).

    A random offset (normal, ``sigma`` m per axis) is reached from the previous one along a
    minimum-jerk profile over ``hold`` steps (drawn per segment), then the next is drawn: a smooth
    push, unlike white noise, which position control would mostly filter out. ``gate`` ramps the
    noise in and out (by ``1 / ramp_steps`` per step) where the expert allows it (see
    :meth:`Expert.perturbable`), so grasps, releases and the descents onto them are not perturbed.
    """

    def __init__(self, sigma: float, rng: np.random.Generator, hold: tuple[int, int] = (4, 8), ramp_steps: int = 3):
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        if hold[0] < 1 or hold[1] < hold[0]:
            raise ValueError(f"hold must be 1 <= lo <= hi, got {hold}")
        self.sigma, self.rng, self.hold, self.ramp = float(sigma), rng, (int(hold[0]), int(hold[1])), 1.0 / ramp_steps
        self._a = self._b = np.zeros(3)
        self._k = self._n = 0
        self.gate = 0.0

    def __call__(self, allowed: bool) -> np.ndarray:
        """The offset (3,) to add to this step's executed position."""
        if self._k >= self._n:
            self._a = self._b
            self._b = self.rng.normal(0.0, self.sigma, 3)
            self._n, self._k = int(self.rng.integers(self.hold[0], self.hold[1] + 1)), 0
        self._k += 1
        off = self._a + (self._b - self._a) * float(minjerk(np.array(self._k / self._n)))
        self.gate = min(1.0, self.gate + self.ramp) if allowed else max(0.0, self.gate - self.ramp)
        return self.gate * off


def rollout(
    sim,
    expert: Expert,
    max_steps: int | None = None,
    images: bool = False,
    noise: PositionNoise | None = None,
    fine_noise: PositionNoise | None = None,
) -> dict:
    """Run one expert episode at 10 Hz; 100 Hz control interpolates linearly between actions.

    With ``noise``, the executed position is the expert's plan plus ``noise``'s offset, while the
    recorded ``action`` is the expert's correction from where the hand is (the expert is told the
    executed action at every step). The injected noise, ``executed - action``, is thus the offset
    less the part of the previous offset the correction would have removed; defining it by the
    offset keeps the perturbed path smooth and within ``sigma`` of the plan (a push added to the
    correction instead would accumulate while it lasts). ``fine_noise`` adds its horizontal
    offset where :meth:`Expert.fine_perturbable` (an insertion's carry and descent; near the
    socket ``noise`` is off): the data then shows millimetre corrections onto the hole's axis.

    Returns arrays ``obs`` (T, D_o), ``action`` (T, 10), ``executed`` (T, 10), ``ee_pos`` (T, 3),
    ``deviation`` (T, 3) (how far the hand was off the plan when the step's action was chosen),
    ``offset`` (T, 3) (the noise offset from the plan executed at the step; zeros without noise),
    optional ``img_<cam>`` (T, H, W, 3), and ``success`` (bool), ``failed`` (bool), ``steps`` (int),
    ``noisy_steps`` (int, steps with a non-zero injected offset).
    """
    ticks = int(round(sim.control_hz * DT))
    max_steps = max_steps or int(np.ceil(sim.time_limit / DT))
    prev = sim.read_state().as_action()
    obs, acts, execd, ee, dev, offs, imgs = [], [], [], [], [], [], {}
    for _ in range(max_steps):
        o = sim.observe()
        a = expert.act(prev)
        if a is None:
            break
        e, off = a, np.zeros(3)
        if noise is not None:
            off = noise(expert.perturbable())
        if fine_noise is not None:
            off = off + fine_noise(expert.fine_perturbable()) * np.array([1.0, 1.0, 0.0])
        if noise is not None or fine_noise is not None:
            if np.any(off) or np.any(expert.deviation):
                e = a.copy()
                e[:3] = expert.nominal[:3] + off
        obs.append(o.lowdim)
        acts.append(a)
        execd.append(e)
        ee.append(o.lowdim[:3])
        dev.append(expert.deviation)
        offs.append(off)
        if images:
            for c, im in o.images.items():
                imgs.setdefault(c, []).append(im)
        execute_step(sim, prev, e, ticks)
        prev = e
        if sim.failed():
            break
    act_arr = np.asarray(acts, np.float32).reshape(len(acts), 10)
    exe_arr = np.asarray(execd, np.float32).reshape(len(execd), 10)
    out = {
        "obs": np.asarray(obs, np.float32).reshape(len(obs), sim.obs_dim),
        "action": act_arr,
        "executed": exe_arr,
        "ee_pos": np.asarray(ee, np.float32).reshape(len(ee), 3),
        "deviation": np.asarray(dev, np.float32).reshape(len(dev), 3),
        "offset": np.asarray(offs, np.float32).reshape(len(offs), 3),
        "success": bool(sim.success() and not sim.failed()),
        "failed": bool(sim.failed()),
        "steps": len(acts),
        "noisy_steps": int(np.any(exe_arr != act_arr, axis=1).sum()),
    }
    for c, ims in imgs.items():
        out[f"img_{c}"] = np.asarray(ims, np.uint8)
    return out


def run_expert(sim, seed: int, style: str = "scripted", **kw) -> dict:
    """Reset ``sim`` to ``seed`` and roll out the expert (seeded from the same seed)."""
    sim.reset(seed)
    return rollout(sim, Expert(sim, seed + 7919, style), **kw)
