"""``lago collect``: record expert demonstrations into a zarr dataset.

Layout (zarr v3 group, Diffusion Policy ReplayBuffer style):
``data/obs`` (N, D_o) f32, ``data/action`` (N, 10) f32, ``data/goal`` (N, 3) f32, ``data/ee_pos``
(N, 3) f32, optional ``data/img_<camera>`` (N, 96, 96, 3) u8, ``meta/episode_ends`` (E,) i64.
Attributes: task, obs_dim, action_dim, dt, expert, obstacles, obs_keys, plus attempts, seed.

Only successful episodes are kept; every attempt (seed, seed+1, ...) is counted.

Demonstrations with recoveries (``perturb`` > 0, DART-style): the executed position is the
expert's plan plus smooth noise (:class:`services.robot_sim.expert.PositionNoise`, ``perturb`` m
per axis), while the recorded ``action`` is the expert's correction from the perturbed state;
``data/executed`` (N, 10) then holds what was executed. Perturbed episodes that fail are dropped
and counted (``dropped``). A share ``clean_frac`` of the attempts is collected without noise.
Insertions can also get fine noise (``perturb_fine`` m per horizontal axis) on the carry to the
socket and the descent onto it (near the socket the coarse noise is off), down to
``ExpertConfig.fine_margin`` above first contact: the data then shows the millimetre
corrections onto the hole's axis.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import zarr

from services.robot_sim.expert import DT, STYLES, Expert, ExpertConfig, PositionNoise, rollout
from services.robot_sim.sim import CAMERAS, SimRobot
from services.robot_sim.tasks import TASK_NAMES

GRIP_THRESHOLD = 0.5
PERTURB_DEFAULT = 0.0  # m: position noise of a collection (0: clean demonstrations)
PERTURB_SUGGESTED = 0.03  # m: what a bare ``--perturb`` means (cup_transfer: 43/50 against 2/50 at 0.015)
PERTURB_HOLD = (4, 8)  # steps over which the noise moves to its next random offset
NOISE_SEED_OFFSET = 104729  # the noise of attempt seed s is drawn from seed s + this
FINE_NOISE_SEED_OFFSET = 130363  # and its fine noise from s + this (its own stream)


def goal_labels(action: np.ndarray, ee_pos: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """EE position at the next gripper open/close event strictly after each step.

    An event is a step whose commanded gripper crosses ``GRIP_THRESHOLD`` relative to the previous
    step. Steps with no later event get the episode's final EE position.
    """
    action = np.asarray(action)
    ee_pos = np.asarray(ee_pos)
    if action.ndim != 2 or action.shape[1] != 10:
        raise ValueError(f"action must be (N, 10), got {action.shape}")
    if ee_pos.shape != (action.shape[0], 3):
        raise ValueError(f"ee_pos must be ({action.shape[0]}, 3), got {ee_pos.shape}")
    goal = np.empty_like(ee_pos, dtype=np.float32)
    start = 0
    for end in np.asarray(episode_ends, dtype=np.int64):
        if end <= start or end > action.shape[0]:
            raise ValueError(f"episode_ends must be increasing and <= N, got {list(episode_ends)}")
        closed = action[start:end, 9] < GRIP_THRESHOLD
        events = np.flatnonzero(closed[1:] != closed[:-1]) + 1  # local step indices
        for t in range(end - start):
            later = events[events > t]
            goal[start + t] = ee_pos[start + later[0]] if len(later) else ee_pos[end - 1]
        start = int(end)
    return goal


def collect(
    task: str,
    episodes: int,
    out: str | Path,
    images: bool = False,
    expert: str = "scripted",
    seed: int = 0,
    force: bool = False,
    obstacles: bool = False,
    max_attempts: int | None = None,
    cameras: tuple[str, ...] = CAMERAS,
    image_size: int = 96,
    progress: bool = True,
    perturb: float = PERTURB_DEFAULT,
    clean_frac: float = 0.0,
    insert_miss: float = 0.0,
    perturb_fine: float = 0.0,
    dwell: int = 0,
) -> dict:
    """Collect ``episodes`` successful demonstrations of ``task`` into the zarr group at ``out``.

    ``perturb``: position noise (m per axis) for demonstrations with recoveries (see the module
    doc); ``clean_frac``: share of the attempts collected without it; ``insert_miss``: share of
    the insertions whose first try misses the hole on purpose and recovers
    (:attr:`~services.robot_sim.expert.ExpertConfig.insert_miss_prob`); ``perturb_fine``:
    horizontal noise (m per axis) on an insertion's final descent, in every attempt; ``dwell``:
    steps the expert holds still before each close and each final descent
    (:attr:`~services.robot_sim.expert.ExpertConfig.dwell`).

    Returns ``{"episodes", "success_rate", "steps", "attempts", "out", "perturbed", "dropped",
    "clean_failed", "noisy_step_frac", "deviation_rms"}`` (``perturbed``: kept episodes collected
    with noise; ``dropped``: perturbed attempts that failed; ``clean_failed``: clean attempts that
    failed; ``deviation_rms``: RMS distance of the hand from the plan over the kept steps, m).
    Raises FileExistsError when ``out`` exists and ``force`` is false.
    """
    if task not in TASK_NAMES:
        raise ValueError(f"task must be one of {TASK_NAMES}, got {task!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if expert not in STYLES:
        raise ValueError(f"expert must be one of {STYLES}, got {expert!r}")
    if expert == "keyboard" and task != "pick_place":
        raise ValueError("expert='keyboard' is only provided for task 'pick_place'")
    if not perturb >= 0:
        raise ValueError(f"perturb must be >= 0 (m), got {perturb}")
    if not 0.0 <= clean_frac <= 1.0:
        raise ValueError(f"clean_frac must be in [0, 1], got {clean_frac}")
    if not 0.0 <= insert_miss <= 1.0:
        raise ValueError(f"insert_miss must be in [0, 1], got {insert_miss}")
    if not perturb_fine >= 0:
        raise ValueError(f"perturb_fine must be >= 0 (m), got {perturb_fine}")
    if isinstance(dwell, bool) or not (isinstance(dwell, int) and 0 <= dwell <= 20):
        raise ValueError(f"dwell must be an int of 0-20 steps, got {dwell!r}")
    expert_cfg = ExpertConfig(insert_miss_prob=float(insert_miss), dwell=dwell)
    out = Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"output {out} already exists (use --force to overwrite)")
    # the simulator checks the cameras and the image size: before --force removes anything
    sim = SimRobot(task, seed=seed, obstacles=obstacles, images=images, cameras=cameras, image_size=image_size)
    if perturb_fine > 0 and not any(j.contact_above_place > 0 for j in sim.task.expert_jobs()):
        sim.close()
        raise ValueError(f"perturb_fine: {task} has no insertion (it perturbs the descent onto a socket)")
    if out.exists():
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    max_attempts = max_attempts or 3 * episodes + 10
    root = zarr.open_group(str(out), mode="w")
    D = sim.obs_dim
    arrs = {
        "obs": root.create_array("data/obs", shape=(0, D), dtype="float32", chunks=(4096, D)),
        "action": root.create_array("data/action", shape=(0, 10), dtype="float32", chunks=(4096, 10)),
        "ee_pos": root.create_array("data/ee_pos", shape=(0, 3), dtype="float32", chunks=(4096, 3)),
    }
    if perturb > 0 or perturb_fine > 0:
        arrs["executed"] = root.create_array("data/executed", shape=(0, 10), dtype="float32", chunks=(4096, 10))
    if images:
        for c in cameras:
            arrs[f"img_{c}"] = root.create_array(
                f"data/img_{c}",
                shape=(0, sim.image_size, sim.image_size, 3),
                dtype="uint8",
                chunks=(128, sim.image_size, sim.image_size, 3),
            )
    ends: list[int] = []
    actions, ee_all = [], []
    attempts, total = 0, 0
    perturbed, dropped, clean_failed, noisy, dev_sq = 0, 0, 0, 0, 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"collect {task}", unit="ep", file=sys.stderr)
    try:
        while len(ends) < episodes and attempts < max_attempts:
            s = seed + attempts
            attempts += 1
            sim.reset(s)
            noise = None
            if perturb > 0:
                nrng = np.random.default_rng(s + NOISE_SEED_OFFSET)
                if nrng.random() >= clean_frac:
                    noise = PositionNoise(perturb, nrng, PERTURB_HOLD)
            fine = None
            if perturb_fine > 0:
                fine = PositionNoise(perturb_fine, np.random.default_rng(s + FINE_NOISE_SEED_OFFSET), PERTURB_HOLD)
            ep = rollout(sim, Expert(sim, s + 7919, expert, expert_cfg), images=images, noise=noise, fine_noise=fine)
            if not ep["success"]:
                if noise is not None or fine is not None:
                    dropped += 1
                else:
                    clean_failed += 1
                continue
            perturbed += noise is not None or fine is not None
            noisy += ep["noisy_steps"]
            dev_sq += float(np.sum(ep["deviation"].astype(np.float64) ** 2))
            for k, arr in arrs.items():
                arr.append(ep[k], axis=0)
            actions.append(ep["action"])
            ee_all.append(ep["ee_pos"])
            total += ep["steps"]
            ends.append(total)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{len(ends) / attempts:.2f}", dropped=dropped)
    finally:
        if bar is not None:
            bar.close()
        sim.close()
    ends_arr = np.asarray(ends, dtype=np.int64)
    if ends:
        goal = goal_labels(np.concatenate(actions), np.concatenate(ee_all), ends_arr)
    else:
        goal = np.zeros((0, 3), np.float32)
    root.create_array("data/goal", data=goal.astype(np.float32), chunks=(4096, 3))
    root.create_array("meta/episode_ends", data=ends_arr, chunks=(max(len(ends_arr), 1),))
    root.attrs.update(
        {
            "task": task,
            "obs_dim": int(D),
            "action_dim": 10,
            "dt": DT,
            "expert": expert,
            "obstacles": bool(obstacles),
            "obs_keys": [[k, int(n)] for k, n in sim.obs_keys],
            "attempts": int(attempts),
            "seed": int(seed),
            "cameras": list(cameras) if images else [],
            "perturb": float(perturb),
            "clean_frac": float(clean_frac),
            "insert_miss": float(insert_miss),
            "perturb_fine": float(perturb_fine),
            "dwell": int(dwell),
            "perturbed_episodes": int(perturbed),
            "dropped": int(dropped),
        }
    )
    return {
        "episodes": len(ends),
        "success_rate": len(ends) / max(attempts, 1),
        "steps": int(total),
        "attempts": attempts,
        "out": str(out),
        "perturbed": int(perturbed),
        "dropped": int(dropped),
        "clean_failed": int(clean_failed),
        "noisy_step_frac": noisy / max(total, 1),
        "deviation_rms": float(np.sqrt(dev_sq / max(total, 1))),
    }


def load_dataset(path: str | Path) -> dict:
    """Read a collected dataset into memory: ``{"attrs", "episode_ends", <data arrays>}``."""
    root = zarr.open_group(str(path), mode="r")
    out = {"attrs": dict(root.attrs), "episode_ends": np.asarray(root["meta/episode_ends"][:])}
    for name in root["data"].array_keys():
        out[name] = np.asarray(root[f"data/{name}"][:])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago collect",
        description="Record scripted expert demonstrations "
        "of a simulated task into a zarr dataset (only successful episodes are kept).",
    )
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--episodes", type=int, required=True, help="number of successful episodes to keep")
    p.add_argument("--images", action="store_true", help="also record camera images (see --cameras, --image-size)")
    p.add_argument(
        "--cameras",
        type=lambda v: tuple(c for c in v.split(",") if c),
        default=CAMERAS,
        help=f"with --images: cameras to record (default {','.join(CAMERAS)})",
    )
    p.add_argument(
        "--image-size",
        type=int,
        default=96,
        help="with --images: square image side in pixels (default 96; a policy trained on the data "
        "is evaluated at the same size)",
    )
    p.add_argument(
        "--expert",
        default="scripted",
        choices=STYLES,
        help="demonstrator style (keyboard: axis-aligned piecewise, pick_place only)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first attempt (attempt i uses seed+i)")
    p.add_argument("--obstacles", action="store_true", help="use the unseen-obstacles variant (not for training)")
    p.add_argument("--out", required=True, help="output directory (zarr group)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument(
        "--perturb",
        type=float,
        nargs="?",
        const=PERTURB_SUGGESTED,
        default=PERTURB_DEFAULT,
        metavar="SIGMA",
        help="demonstrations with recoveries (DART-style): execute the expert's plan plus smooth "
        "position noise of SIGMA m per axis (a new random offset every 4-8 steps, reached along "
        "a minimum-jerk profile; none during grasps, releases and the descents onto them) while "
        "recording the expert's correction from the perturbed state as the action; perturbed "
        f"episodes that fail are dropped and counted. Bare --perturb: {PERTURB_SUGGESTED}; "
        f"default {PERTURB_DEFAULT} (clean demonstrations)",
    )
    p.add_argument(
        "--clean-frac",
        type=float,
        default=0.0,
        metavar="F",
        help="with --perturb: share of the attempts collected without noise (default 0)",
    )
    p.add_argument(
        "--insert-miss",
        type=float,
        default=0.0,
        metavar="P",
        help="insertion tasks (peg_insertion): the share of episodes whose first try is set down "
        "4-12 mm off the hole, pressed onto the socket's top, lifted and re-centred, so the data "
        "shows the recovery from a jam (default 0: every insertion goes straight in)",
    )
    p.add_argument(
        "--perturb-fine",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="insertion tasks: horizontal position noise of SIGMA m per axis on the carry to the "
        "socket and the descent onto it (near the socket --perturb's noise is off), ending 1 cm "
        "above first contact, so the data shows millimetre corrections onto the hole's axis "
        "(default 0; e.g. 0.003)",
    )
    p.add_argument(
        "--dwell",
        type=int,
        default=0,
        metavar="N",
        help="the scripted expert holds still N steps (0.1 s each) where it closes on a body and "
        "above where it sets one down, before the close and before the final descent, so a policy "
        "whose timing is a step off still closes and descends from rest (default 0; 0-20; on "
        "peg_insertion 4 steps did not help, reports/training.md section 21)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help='print {"episodes", "success_rate", "steps"} on stdout (with --perturb also "perturbed", '
        '"dropped", "deviation_rms")',
    )
    args = p.parse_args(argv)
    if Path(args.out).exists() and not args.force:
        print(f"error: output {args.out} already exists (use --force to overwrite)", file=sys.stderr)
        return 2
    try:
        res = collect(
            args.task,
            args.episodes,
            args.out,
            images=args.images,
            cameras=args.cameras,
            image_size=args.image_size,
            expert=args.expert,
            seed=args.seed,
            force=args.force,
            obstacles=args.obstacles,
            progress=True,
            perturb=args.perturb,
            clean_frac=args.clean_frac,
            insert_miss=args.insert_miss,
            perturb_fine=args.perturb_fine,
            dwell=args.dwell,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        keys = ["episodes", "success_rate", "steps"] + (
            ["perturbed", "dropped", "deviation_rms"] if args.perturb or args.perturb_fine else []
        )
        print(json.dumps({k: res[k] for k in keys}))
    else:
        extra = ""
        if args.perturb or args.perturb_fine:
            extra = (
                f"; {res['perturbed']} perturbed, {res['dropped']} perturbed attempts dropped, hand "
                f"{res['deviation_rms'] * 100:.1f} cm RMS off the plan"
            )
        print(
            f"kept {res['episodes']} episodes ({res['steps']} steps) from {res['attempts']} attempts "
            f"(success rate {res['success_rate']:.2f}{extra}) -> {res['out']}",
            file=sys.stderr,
        )
    return 0 if res["episodes"] >= args.episodes else 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
