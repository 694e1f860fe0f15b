"""Quick checks of a checkpoint without the stack, to follow training and to separate policy
problems from pipeline problems:

- ``open-loop``: on demonstration windows, the mean position error of the first T_a predicted
  actions against the demonstration, and their jitter (mean norm of the second difference)
  next to the demonstrations' own jitter;
- ``closed-loop``: synchronous rollouts in the simulator in one process (no latency, no planner
  or refiner; the 10 Hz actions are followed by linear interpolation exactly as the scripted
  experts are), so a failure here is the policy's, not the pipeline's. A conditioned variant
  (la_cfg) runs its unconditional branch, unless ``--condition`` gives it the previous chunk's
  actions not yet executed: the committed plan the executor would send at δ = 0.

This is a diagnostic; ``lago eval`` is the evaluation (real services over Zenoh).

    python -m lago.eval.policy_check runs/train/pick_place_la_cfg --data data/pick_place --episodes 5
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

import numpy as np

from common.config import DEFAULT_TIMING

#: first seed of closed-loop checks: demonstrations are collected from seed 0 on
HELD_OUT_SEED = 1000


def _cameras(policy) -> tuple[str, ...]:
    """The cameras an image policy reads; () for a low-dim one (or a policy without a model
    config, such as the baseline regressor)."""
    return tuple(getattr(getattr(policy, "cfg", None), "cameras", ()) or ())


def open_loop(policy, data: str, n: int = 30, horizon: int = 8) -> dict:
    import zarr

    g = zarr.open_group(data, mode="r")
    obs, act = np.asarray(g["data/obs"]), np.asarray(g["data/action"])
    ends = np.asarray(g["meta/episode_ends"])
    starts = np.concatenate([[0], ends[:-1]])
    T_o = policy.n_obs_steps
    cams = _cameras(policy)
    missing = [c for c in cams if f"img_{c}" not in g["data"]]
    if missing:
        raise ValueError(f"data: {data} has no images of {missing} (collect with --images)")
    imgs = {c: g[f"data/img_{c}"] for c in cams}  # read window by window: images are large
    rng = np.random.default_rng(0)
    errs, jit = [], []
    for _ in range(n):
        e = rng.integers(len(ends))
        if ends[e] - starts[e] <= T_o + horizon:
            continue
        t = int(rng.integers(starts[e] + T_o - 1, ends[e] - horizon))
        frames = {c: np.asarray(v[t - T_o + 1 : t + 1]) for c, v in imgs.items()} or None
        a, _ = policy.predict(obs[t - T_o + 1 : t + 1], None, seed=t, images=frames)
        errs.append(np.linalg.norm(a[:horizon, :3] - act[t : t + horizon, :3], axis=1).mean())
        jit.append(np.linalg.norm(np.diff(a[:horizon, :3], 2, axis=0), axis=1).mean())
    demo_jit = float(np.linalg.norm(np.diff(act[:, :3], 2, axis=0), axis=1).mean())
    return {
        "pos_err_m": float(np.mean(errs)),
        "jitter_m": float(np.mean(jit)),
        "demo_jitter_m": demo_jit,
        "windows": len(errs),
    }


def closed_loop(
    policy,
    task: str,
    episodes: int,
    seed: int = HELD_OUT_SEED,
    T_a: int = DEFAULT_TIMING.T_a,
    progress: bool = False,
    condition: bool = False,
    num_steps: int | None = None,
) -> dict:
    """Synchronous rollouts; besides the success rate, how far the normalized observations the
    policy saw left the training range [-1, 1]: per observation component, the largest |x_n|
    over all rollouts, and the fraction of steps with any |x_n| > 1.1.

    ``condition``: each chunk after an episode's first is conditioned on the previous chunk's
    actions from T_a on (T_f of them; none where the chunk is shorter), as a conditioned
    variant is in the stack at δ = 0; the first chunk, like the executor's, has none.
    ``num_steps``: DDIM steps per chunk (None: the checkpoint's)."""
    from services.robot_sim.expert import execute_step
    from services.robot_sim.sim import SimRobot

    cams = _cameras(policy)
    cam_kw = dict(images=True, cameras=cams, image_size=int(policy.cfg.image_size[0])) if cams else {}
    sim = SimRobot(task, seed=seed, **cam_kw)
    ticks = int(round(sim.control_hz * 0.1))

    def frames(obs_list) -> dict | None:  # the last T_o frames of each camera, for the policy
        if not cams:
            return None
        last = obs_list[-policy.n_obs_steps :]
        return {c: np.stack([o.images[c] for o in last]) for c in cams}

    from services.inference.dataset import derived_obs_keys

    keys = derived_obs_keys(sim.obs_keys, policy.obs_features)
    # a policy without a model config (the baseline regressor) takes no condition
    n_future = int(getattr(getattr(policy, "cfg", None), "n_future_steps", 0) or 0)
    outcomes, seen = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"closed loop {task}", file=sys.stderr, dynamic_ncols=True)
    try:
        for ep in range(episodes):
            sim.reset(seed + ep)
            prev = sim.read_state().as_action()
            obs_list = [sim.observe()] * policy.n_obs_steps
            step = 0
            future = None
            while not sim.done():
                low = np.stack([o.lowdim for o in obs_list[-policy.n_obs_steps :]])
                acts, _ = policy.predict(low, future, seed=seed + step, images=frames(obs_list), num_steps=num_steps)
                if condition and 0 < n_future and T_a + n_future <= len(acts):
                    future = acts[T_a : T_a + n_future]
                for a in acts[:T_a]:
                    execute_step(sim, prev, a, ticks)
                    prev, step = a, step + 1
                    obs_list.append(sim.observe())
                    if sim.done():
                        break
            hist = [o.lowdim for o in obs_list]
            outcomes.append(bool(sim.success()))
            seen.append(np.abs(policy.normalizer.normalize("obs", policy.derive(np.asarray(hist, np.float32)))))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(sr=f"{np.mean(outcomes):.2f}")
    finally:
        if bar is not None:
            bar.close()
        sim.close()
    out = {
        "episodes": episodes,
        "sr": float(np.mean(outcomes)) if outcomes else float("nan"),
        "successes": int(np.sum(outcomes)),
    }
    if seen:
        allv = np.concatenate(seen)
        out["obs_out_of_range_frac"] = round(float(np.mean(allv.max(axis=1) > 1.1)), 4)
        i, worst = 0, {}
        for k, n in keys:
            worst[k] = round(float(allv[:, i : i + n].max()), 2)
            i += n
        out["obs_max_abs_norm"] = worst
    return out


def replay_demos(data: str, episodes: int, task: str | None = None) -> dict:
    """Replay the first ``episodes`` demonstrations' recorded actions on their own seeds, with the
    closed-loop check's execution (linear interpolation over the 10 ticks of a step), holding the
    last action until the episode ends. Success here means the action labels and the execution
    scheme reproduce the demonstrations; a policy that fails can then be blamed alone."""
    import zarr

    from services.robot_sim.expert import execute_step
    from services.robot_sim.sim import SimRobot

    g = zarr.open_group(data, mode="r")
    act = np.asarray(g["data/action"])
    ends = np.asarray(g["meta/episode_ends"])
    starts = np.concatenate([[0], ends[:-1]])
    if int(g.attrs.get("attempts", len(ends))) != len(ends):
        raise ValueError(
            f"data: {data} kept {len(ends)} of {g.attrs.get('attempts')} attempts, "
            "so episode i is not seed + i; replay needs an all-success collection"
        )
    seed0 = int(g.attrs.get("seed", 0))
    sim = SimRobot(task or str(g.attrs["task"]), seed=seed0)
    ticks = int(round(sim.control_hz * 0.1))
    ok = []
    try:
        for e in range(min(episodes, len(ends))):
            sim.reset(seed0 + e)
            prev = sim.read_state().as_action()
            for a in act[starts[e] : ends[e]]:
                execute_step(sim, prev, a, ticks)
                prev = a
                if sim.done():
                    break
            while not sim.done():
                sim.command(prev)
                sim.advance()
            ok.append(bool(sim.success()))
    finally:
        sim.close()
    return {"episodes": len(ok), "sr": float(np.mean(ok)) if ok else float("nan"), "seeds_from": seed0}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lago.eval.policy_check", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", help="a `lago collect` dataset for the open-loop check")
    p.add_argument("--task", default=None, help="task for the closed-loop check (default: the dataset's)")
    p.add_argument("--episodes", type=int, default=0, help="closed-loop rollouts (0: skip)")
    p.add_argument("--windows", type=int, default=30)
    p.add_argument(
        "--t-a",
        type=int,
        default=DEFAULT_TIMING.T_a,
        help="closed loop: actions executed per chunk (default %(default)s)",
    )
    p.add_argument(
        "--seed", type=int, default=HELD_OUT_SEED, help="closed loop: seed of the first episode (default %(default)s)"
    )
    p.add_argument(
        "--condition",
        action="store_true",
        help="closed loop, la_cfg: condition each chunk on the previous one's actions not yet "
        "executed (the committed plan at δ = 0); default: the unconditional branch",
    )
    p.add_argument(
        "--ddim-steps",
        type=int,
        default=None,
        help="closed loop: DDIM steps per chunk (default: the checkpoint's, usually 8)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--replay-demos",
        type=int,
        default=0,
        help="also replay the first N demonstrations of --data on their own seeds (0: skip)",
    )
    args = p.parse_args(argv)
    import torch

    from services.inference.policy import Policy

    torch.set_num_threads(1)
    policy = Policy.load(args.checkpoint)
    out: dict = {"checkpoint": args.checkpoint}
    if args.data:
        out["open_loop"] = open_loop(policy, args.data, args.windows)
    task = args.task
    if task is None and args.data:
        import zarr

        task = str(zarr.open_group(args.data, mode="r").attrs["task"])
    if args.replay_demos:
        if not args.data:
            print("--replay-demos needs --data", file=sys.stderr)
            return 2
        out["replay_demos"] = replay_demos(args.data, args.replay_demos, task)
    if args.episodes:
        if task is None:
            print("--task or --data is needed for the closed-loop check", file=sys.stderr)
            return 2
        if not 1 <= args.t_a <= policy.cfg.horizon:
            print(f"--t-a must be in 1..{policy.cfg.horizon}", file=sys.stderr)
            return 2
        if args.ddim_steps is not None and not 1 <= args.ddim_steps <= policy.schedule.num_train_steps:
            print(f"--ddim-steps must be in 1..{policy.schedule.num_train_steps}", file=sys.stderr)
            return 2
        out["closed_loop"] = closed_loop(
            policy,
            task,
            args.episodes,
            seed=args.seed,
            T_a=args.t_a,
            progress=not args.no_progress,
            condition=args.condition,
            num_steps=args.ddim_steps,
        )
        out["closed_loop"]["t_a"] = args.t_a
        out["closed_loop"]["ddim_steps"] = args.ddim_steps or policy.sampler.num_steps
        out["closed_loop"]["condition"] = args.condition
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
