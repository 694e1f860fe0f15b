"""How far off the hole does a peg policy bring the peg, and is it the command or the tracking?

    python scripts/peg_contact.py runs/train/peg_la_cfg_n1000/ckpt_0006000 --episodes 20
    python scripts/peg_contact.py --regressor data/peg_insertion_dart030_n1000 --episodes 20
    python scripts/peg_contact.py CHECKPOINT --open-loop data/peg_insertion_dart030

Rolls the policy out in process (``lago.eval.policy_check``'s execution: no latency, planner or
refiner) on held-out seeds. At the first step where the peg's bottom is within 4 mm above the
socket's top and within 3 cm of the hole, it records the bottom's offset from the hole's centre
(largest horizontal axis), the offset the command of that step implies if the hand reached it
with the peg fixed in the fingers (the policy's error), and how far the hand lags its command
(the tracking's), with the peg's tilt from upright there and where it was first lifted 3 cm
(what the grasp left it at). At the first command to close the gripper it records the hand's
speed and its offset from the peg's axis and centre. The hole's clearance is 1.5 mm per side.
``--regressor DATA`` trains the MLP chunk regressor of ``lago.eval.bc_baseline`` on DATA first
(its recipe options below); ``--expert`` measures the scripted expert (one action per chunk),
the reference.
``--open-loop DATA`` measures the policy's error near the socket on demonstrations instead.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

LIFTED = 0.03  # m: the peg's bottom this far above the table counts as lifted


class ExpertPolicy:
    """The scripted expert behind the policy interface, one action per chunk (run with T_a = 1)."""

    n_obs_steps = 1

    def __init__(self, sim):
        self.sim, self.expert, self.last = sim, None, None

    def reset(self) -> None:
        self.expert = None

    def predict(self, obs, future=None, **_):
        from services.robot_sim.expert import Expert

        if self.expert is None:  # planned from the scene just reset
            self.expert = Expert(self.sim, seed=0)
        a = self.expert.act()
        self.last = self.last if a is None else np.asarray(a, np.float32)
        return self.last[None], np.zeros(3, np.float32)


def contact_offsets(policy, episodes: int, seed: int, T_a: int, num_steps: int | None = None, sim=None) -> list[dict]:
    """One row per episode: its seed, success and (when the peg reached the socket) the offsets
    at that step. ``sim``: a peg_insertion :class:`SimRobot` to use (closed here either way)."""
    from services.robot_sim.collect import GRIP_THRESHOLD
    from services.robot_sim.expert import DT, execute_step
    from services.robot_sim.sim import SimRobot
    from services.robot_sim.tasks.peg_insertion import PEG_HALF, SOCKET_H

    sim = sim or SimRobot("peg_insertion", seed=seed)
    ticks = int(round(sim.control_hz * 0.1))
    rows = []
    try:
        for ep in range(episodes):
            sim.reset(seed + ep)
            if hasattr(policy, "reset"):
                policy.reset()
            prev = sim.read_state().as_action()
            obs = [sim.observe()] * policy.n_obs_steps
            step, rec, lift_tilt, grasp = 0, None, None, {}
            while not sim.done():
                low = np.stack([o.lowdim for o in obs[-policy.n_obs_steps :]])
                acts, _ = policy.predict(low, None, seed=seed + step, num_steps=num_steps)
                for a in acts[:T_a]:
                    p, R = sim.task.body_pose("peg")
                    bottom = p - PEG_HALF * R[:, 2]
                    err = bottom[:2] - sim.task.hole_xy
                    near = bottom[2] < SOCKET_H + 0.004 and np.linalg.norm(err) < 0.03 and p[2] > 0.06
                    tilt = round(float(np.degrees(np.arccos(np.clip(R[2, 2], -1, 1)))), 2)
                    if not grasp and a[9] < GRIP_THRESHOLD and p[2] < PEG_HALF + 0.01:
                        # the first close command while the peg stands: where the hand is and how
                        # fast it moves (the expert closes at rest, centred, 25 mm above the centre)
                        hand = obs[-1].lowdim[0:3]
                        speed = np.linalg.norm(hand - obs[max(len(obs) - 2, 0)].lowdim[0:3]) / DT
                        grasp = {
                            "grasp_speed_mm_s": round(float(speed * 1e3), 1),
                            "grasp_xy_mm": round(float(np.abs(hand[:2] - p[:2]).max() * 1e3), 2),
                            "grasp_dz_mm": round(float((hand[2] - p[2]) * 1e3), 2),
                        }
                    if lift_tilt is None and bottom[2] > LIFTED:
                        lift_tilt = tilt  # how the grasp left the peg in the fingers
                    if rec is None and near:
                        hand = obs[-1].lowdim[0:3]
                        lag = a[:2] - hand[:2]
                        rec = {
                            "offset_mm": round(float(np.abs(err).max() * 1e3), 2),
                            "commanded_mm": round(float(np.abs(err + lag).max() * 1e3), 2),
                            "lag_mm": round(float(np.abs(lag).max() * 1e3), 2),
                            "tilt_deg": tilt,
                        }
                    execute_step(sim, prev, a, ticks)
                    prev, step = a, step + 1
                    obs.append(sim.observe())
                    if sim.done():
                        break
            lifted = {} if lift_tilt is None else {"lift_tilt_deg": lift_tilt}
            rows.append({"seed": seed + ep, "success": bool(sim.success()), **grasp, **lifted, **(rec or {})})
    finally:
        sim.close()
    return rows


def near_socket_error(policy, data: str, n: int = 150, T_a: int = 8) -> dict:
    """Open loop on demonstrations: the policy's horizontal error (largest axis, mean over the
    first ``T_a`` actions) against the demonstration's, on ``n`` windows where the carried peg's
    bottom is within 3 cm above the socket's top and 3 cm of the hole (the inputs are the
    demonstration's, so compounding plays no part). Use demonstrations the policy was not
    trained on."""
    import zarr

    from services.robot_sim.collect import GRIP_THRESHOLD
    from services.robot_sim.tasks.peg_insertion import PEG_HALF, SOCKET_H

    g = zarr.open_group(data, mode="r")
    keys = [(str(k), int(m)) for k, m in g.attrs["obs_keys"]]
    if g.attrs.get("task") != "peg_insertion":
        raise ValueError(f"data: {data} is not peg_insertion demonstrations")
    off = {k: sum(m for _, m in keys[:i]) for i, (k, _) in enumerate(keys)}
    obs, act = np.asarray(g["data/obs"]), np.asarray(g["data/action"])
    ends = np.asarray(g["meta/episode_ends"])
    peg, hole = obs[:, off["peg_pos"] : off["peg_pos"] + 3], obs[:, off["hole_pos"] : off["hole_pos"] + 3]
    To = policy.n_obs_steps
    near = (
        (peg[:, 2] - PEG_HALF - SOCKET_H > 0)
        & (peg[:, 2] - PEG_HALF - SOCKET_H < 0.03)
        & (np.abs(peg[:, :2] - hole[:, :2]).max(1) < 0.03)
        & (act[:, 9] < GRIP_THRESHOLD)
    )
    starts = np.concatenate([[0], ends[:-1]])
    ok = np.zeros(len(act), bool)
    for s0, e in zip(starts, ends):
        ok[s0 + To - 1 : e - T_a] = True  # whole windows inside one episode
    idx = np.flatnonzero(near & ok)
    if len(idx) == 0:
        raise ValueError(f"data: {data} has no windows near the socket")
    idx = np.random.default_rng(0).choice(idx, size=min(n, len(idx)), replace=False)
    errs = []
    for t in idx:
        a, _ = policy.predict(obs[t - To + 1 : t + 1], None, seed=int(t))
        errs.append(np.abs(a[:T_a, :2] - act[t : t + T_a, :2]).max(1).mean())
    e = np.asarray(errs) * 1e3
    return {
        "windows": len(e),
        "median_mm": round(float(np.median(e)), 2),
        "p90_mm": round(float(np.percentile(e, 90)), 2),
    }


def summary(rows: list[dict]) -> dict:
    """Medians of each figure over the episodes that have it (the offsets: those that reached
    the socket; the grasp: those that closed on the standing peg), successes and failures."""
    keys = (
        "offset_mm",
        "commanded_mm",
        "lag_mm",
        "grasp_speed_mm_s",
        "grasp_xy_mm",
        "grasp_dz_mm",
        "lift_tilt_deg",
        "tilt_deg",
    )

    def med(sel) -> dict:
        return {k: (round(float(np.median(v)), 2) if (v := [r[k] for r in sel if k in r]) else None) for k in keys}

    return {
        "episodes": len(rows),
        "successes": sum(r["success"] for r in rows),
        "reached_socket": sum("offset_mm" in r for r in rows),
        "all": med(rows),
        "success": med([r for r in rows if r["success"]]),
        "failure": med([r for r in rows if not r["success"]]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", nargs="?", help="a peg_insertion checkpoint (or use --regressor)")
    p.add_argument("--regressor", metavar="DATA", help="train lago.eval.bc_baseline's regressor on DATA instead")
    p.add_argument("--expert", action="store_true", help="measure the scripted expert instead (the reference)")
    p.add_argument("--steps", type=int, default=3000, help="--regressor: training steps (default 3000)")
    p.add_argument("--obs-features", default="pairwise", help="--regressor: observation features")
    p.add_argument("--action-frame", default="ee", help="--regressor: action frame")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=2000, help="seed of the first episode (default 2000, held out)")
    p.add_argument("--t-a", type=int, default=8, help="actions executed per chunk (default 8)")
    p.add_argument("--ddim-steps", type=int, default=None, help="diffusion checkpoints: DDIM steps per chunk")
    p.add_argument("--rows", action="store_true", help="also print each episode's row")
    p.add_argument(
        "--open-loop",
        metavar="DATA",
        help="instead of rolling out: the open-loop error near the socket on the demonstrations DATA",
    )
    a = p.parse_args(argv)
    if sum((a.checkpoint is not None, a.regressor is not None, a.expert)) != 1:
        print("error: give one of a checkpoint, --regressor DATA or --expert", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    sim = None
    if a.expert:
        from services.robot_sim.sim import SimRobot

        sim = SimRobot("peg_insertion", seed=a.seed)
        policy, a.t_a = ExpertPolicy(sim), 1
    elif a.regressor:
        from lago.eval.bc_baseline import RegressorConfig, train_regressor

        cfg = RegressorConfig(
            steps=a.steps, norm="rot_identity", obs_features=a.obs_features, action_frame=a.action_frame
        )
        policy, _ = train_regressor(a.regressor, cfg)
    else:
        from services.inference.policy import Policy

        policy = Policy.load(a.checkpoint, device="cpu")
    if a.open_loop:
        if a.expert:
            print("error: --open-loop measures a policy, not the expert", file=sys.stderr)
            return 2
        print(json.dumps(near_socket_error(policy, a.open_loop, T_a=a.t_a)))
        return 0
    rows = contact_offsets(policy, a.episodes, a.seed, a.t_a, a.ddim_steps, sim=sim)
    out = summary(rows)
    if a.rows:
        out["rows"] = rows
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
