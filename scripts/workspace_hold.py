"""How far the simulated hand leaves the workspace box under hostile plans.

Drives the MuJoCo arm (``services/robot_sim``) through the executor's own command path
(``common.exec_command.CommandStream`` on a ``CommittedPlan``, the stepped clock: one command
and one ``advance()`` per control tick) with plans made to leave the box: jumps between the
box's corners and beyond them, straight lines through each face at up to twice ``v_max``,
random far targets, and wild orientations held near a face ("twist"). Reports the largest
distance of the measured TCP outside [workspace_lo, workspace_hi] per kind of plan.

    .venv/bin/python scripts/workspace_hold.py                 # the shipped limits
    .venv/bin/python scripts/workspace_hold.py --a-face none   # face braking at a_max
    .venv/bin/python scripts/workspace_hold.py --per-joint-clip --a-face none  # the old arm
    .venv/bin/python scripts/workspace_hold.py --kinds twist --max-tilt none  # no tilt cone

``tests/robot_sim/test_workspace_hold.py`` runs a short version of the same plans.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import DEFAULT_LIMITS, DEFAULT_TIMING  # noqa: E402
from common.exec_command import CommandStream  # noqa: E402
from common.exec_config import ExecutorConfig  # noqa: E402
from common.exec_plan import CommittedPlan  # noqa: E402
from common.geometry import matrix_to_rot6d, quat_to_matrix  # noqa: E402
from services.robot_sim import arm as arm_mod  # noqa: E402
from services.robot_sim.sim import SimRobot  # noqa: E402

KINDS = ("corners", "faces", "far", "twist")


def random_rot6d(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 6) orientations drawn uniformly (as a forged chunk may carry them)."""
    q = rng.normal(size=(n, 4))
    return np.stack([matrix_to_rot6d(quat_to_matrix(x / np.linalg.norm(x))) for x in q])


def hostile_plan(kind: str, rng: np.random.Generator, n_steps: int, lo, hi, v_max: float):
    """(n_steps, 3) positions, one per action step: a plan of ``kind`` that leaves the box
    ("twist": a point near a face or corner inside it, held while the orientation is wild)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out = np.empty((n_steps, 3))
    k = 0
    while k < n_steps:
        hold = int(rng.integers(2, 9))  # a new target every 0.2-0.8 s
        if kind == "corners":  # a corner of the box, or up to 0.3 m beyond it
            side = rng.integers(0, 2, 3)
            target = np.where(side == 1, hi, lo) + np.where(side == 1, 1.0, -1.0) * rng.uniform(0.0, 0.3, 3)
            seg = np.repeat(target[None], hold, axis=0)
        elif kind == "far":  # anywhere up to 0.3 m outside the box
            seg = np.repeat(rng.uniform(lo - 0.3, hi + 0.3)[None], hold, axis=0)
        elif kind == "twist":  # within 3 cm of a face (of a corner on the axes drawn)
            near = rng.integers(0, 3, 3)  # 0: the low face, 1: the high face, 2: anywhere
            d = rng.uniform(0.0, 0.03, 3)
            target = np.where(near == 0, lo + d, np.where(near == 1, hi - d, rng.uniform(lo, hi)))
            seg = np.repeat(target[None], hold, axis=0)
        else:  # a straight line from inside through one face, at up to 2 v_max per axis
            axis, upper = int(rng.integers(0, 3)), bool(rng.integers(0, 2))
            a = rng.uniform(lo + 0.05, hi - 0.05)
            vel = rng.uniform(-0.3, 0.3, 3) * v_max
            vel[axis] = (1.0 if upper else -1.0) * rng.uniform(0.5, 2.0) * v_max
            hold = int(rng.integers(8, 20))
            seg = a + np.outer(np.arange(hold) * DEFAULT_TIMING.dt, vel)
        m = min(hold, n_steps - k)
        out[k : k + m] = seg[:m]
        k += m
    return out


def _per_joint_clip_track(self, pos, R, gripper):
    """ArmController.track as it was: each joint's step clipped on its own to QD_MAX·dt."""
    q = self.q_ref.copy()
    for _ in range(self.cfg.ik_iters):
        q = np.clip(self.ik_step(q, pos, R), self.lo, self.hi)
    step = np.clip(q - self.q_ref, -arm_mod.QD_MAX * self.control_dt, arm_mod.QD_MAX * self.control_dt)
    q_new = np.clip(self.q_ref + step, self.lo, self.hi)
    q_new = self._cap_tcp_speed(q_new, pos)
    self.qd_ref = (q_new - self.q_ref) / self.control_dt
    self.q_ref = q_new
    self.d.ctrl[self.act] = self.q_ref
    self.d.qfrc_applied[self.dadr] = self.kv * self.qd_ref
    self.d.ctrl[self.fact] = float(np.clip(gripper, 0.0, 1.0)) * arm_mod.FINGER_MAX


def run_episode(sim: SimRobot, cfg: ExecutorConfig, kind: str, seed: int, seconds: float) -> dict:
    """One episode of hostile plans; the largest distance outside the box of the commanded and
    of the measured TCP (m), and where the measured one was worst."""
    sim.reset(seed)
    m = sim.model
    for j in range(m.njnt):  # objects out of the arm's way (beyond the box's back face)
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            sim.task.set_free(m.joint(j).name, [0.0, -0.6 + 0.1 * j, 0.05])
    mujoco.mj_forward(m, sim.data)
    lo, hi = np.asarray(cfg.workspace_lo), np.asarray(cfg.workspace_hi)
    R = cfg.ticks_per_step
    h = 1.0 / cfg.control_hz
    rng = np.random.default_rng(seed)
    stream = CommandStream(cfg, {"starvation_events": 0, "starvation_ticks": 0})
    first = stream.initial(sim.read_state().as_action())
    stream.start(first, 0.0)
    n_steps = int(round(seconds / cfg.dt))
    pos = hostile_plan(kind, rng, n_steps + 2, lo, hi, cfg.v_max)
    plan = CommittedPlan()
    rows = np.repeat(first[None], n_steps + 2, axis=0)
    rows[:, 0:3] = pos
    if kind == "twist":  # a new wild orientation every 0.3 s
        rot = random_rot6d(rng, n_steps // 3 + 2)
        rows[:, 3:9] = np.repeat(rot, 3, axis=0)[: n_steps + 2]
    plan.splice(0, list(range(n_steps + 2)), rows, chunk=0)
    worst_cmd = worst_ee = worst_follow = 0.0
    where = None
    for n in range(1, n_steps * R + 1):
        cmd, _, _ = stream.next(plan, n / R, n, n * h, h)
        worst_cmd = max(worst_cmd, float(np.max(np.maximum(lo - cmd[0:3], cmd[0:3] - hi))))
        sim.command(cmd)
        sim.advance()
        ee = sim.arm.ee_pos()
        worst_follow = max(worst_follow, float(np.linalg.norm(ee - cmd[0:3])))
        out = float(np.max(np.maximum(lo - ee, ee - hi)))
        if out > worst_ee:
            worst_ee, where = out, ee
    return {"cmd": max(worst_cmd, 0.0), "ee": worst_ee, "where": where, "follow": worst_follow}


def measure(
    a_face,
    per_joint_clip: bool,
    seeds,
    seconds: float,
    kinds=KINDS,
    task="pick_place",
    close_decel: float | None = None,
    margin: float | None = None,
    feedforward: bool = True,
    max_tilt: float | None | str = "shipped",
) -> dict:
    """{kind: (worst measured TCP distance outside, worst command distance outside, seed, worst
    distance of the measured TCP from its command)}."""
    upd = {"a_face": DEFAULT_LIMITS.a_max if a_face is None else a_face}
    if margin is not None:
        upd["face_margin"] = margin
    if max_tilt != "shipped":
        upd["max_tilt"] = max_tilt
    lim = DEFAULT_LIMITS.model_copy(update=upd)
    cfg = ExecutorConfig.from_stack(DEFAULT_TIMING, lim, mode="stepped")
    saved = arm_mod.ArmController.track
    if per_joint_clip:
        arm_mod.ArmController.track = _per_joint_clip_track
    arm_cfg = arm_mod.ArmConfig()
    if close_decel is not None:
        arm_cfg = dataclasses.replace(arm_cfg, max_tcp_close_decel=close_decel)
    arm_cfg = dataclasses.replace(arm_cfg, inertia_feedforward=feedforward and arm_cfg.inertia_feedforward)
    sim = SimRobot(task, seed=0, arm_cfg=arm_cfg)
    try:
        res = {}
        for kind in kinds:
            best = (0.0, 0.0, None, 0.0)
            for s in seeds:
                r = run_episode(sim, cfg, kind, s, seconds)
                follow = max(best[3], r["follow"])
                if r["ee"] >= best[0]:
                    best = (r["ee"], max(best[1], r["cmd"]), s, follow)
                else:
                    best = (best[0], max(best[1], r["cmd"]), best[2], follow)
            res[kind] = best
        return res
    finally:
        arm_mod.ArmController.track = saved
        sim.close()


def _tilt_arg(text: str | None) -> float | None | str:
    """``--max-tilt``: absent -> the shipped cone, 'none' -> no cone, else rad."""
    if text is None:
        return "shipped"
    return None if text.lower() == "none" else float(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--a-face", default=None, help="face braking deceleration, m/s^2 ('none': a_max; default: limits.a_face)"
    )
    ap.add_argument("--per-joint-clip", action="store_true", help="the old arm: each joint's step clipped alone")
    ap.add_argument(
        "--close-decel",
        type=float,
        default=None,
        help="the arm's ArmConfig.max_tcp_close_decel, m/s^2 (1e9: off; default: ArmConfig's)",
    )
    ap.add_argument("--margin", type=float, default=None, help="limits.face_margin, m (default: the shipped one)")
    ap.add_argument("--no-feedforward", action="store_true", help="the arm without its inertia feed-forward")
    ap.add_argument("--max-tilt", default=None, help="limits.max_tilt, rad ('none': no cone; default: the shipped one)")
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, of {', '.join(KINDS)}")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args(argv)
    if args.a_face is None:
        a_face = DEFAULT_LIMITS.a_face
    elif args.a_face.lower() == "none":
        a_face = None
    else:
        a_face = float(args.a_face)
    t0 = time.monotonic()
    res = measure(
        a_face,
        args.per_joint_clip,
        range(args.seeds),
        args.seconds,
        close_decel=args.close_decel,
        margin=args.margin,
        feedforward=not args.no_feedforward,
        kinds=tuple(k for k in args.kinds.split(",") if k),
        max_tilt=_tilt_arg(args.max_tilt),
    )
    cd = arm_mod.ArmConfig().max_tcp_close_decel if args.close_decel is None else args.close_decel
    print(
        f"arm: {'per-joint clip' if args.per_joint_clip else 'whole step scaled'}, close decel {cd:g}, "
        f"inertia feed-forward {'off' if args.no_feedforward else 'on'}, "
        f"a_face: {'a_max' if a_face is None else a_face}, margin {args.margin}, max_tilt {args.max_tilt}, {args.seeds} seeds x {args.seconds:g} s per kind"
    )
    for kind, (ee, cmd, seed, follow) in res.items():
        print(
            f"  {kind:8s} TCP outside {ee * 1000:7.2f} mm (seed {seed}), command outside {cmd * 1000:.3f} mm, "
            f"TCP from its command up to {follow * 1000:.0f} mm"
        )
    print(f"  worst TCP outside {max(r[0] for r in res.values()) * 1000:.2f} mm  ({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
