"""Small synthetic datasets in exactly the `lago collect` zarr layout, for inference tests.

Each episode: the end-effector moves in a straight line from a random start to a random
object, closes the gripper there, then carries it to a random place point and opens it.
obs = [ee_pos(3), rot6d(6), gripper(1), object_pos(3)] (13); the rotation is constant, so some
obs/action dims are constant (exercises the normalizer's constant-dim handling).
action[k] = the pose target + gripper commanded for step k (= the state reached at k+1).
goal[k] = ee position at the next gripper open/close event after step k (final position if none).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

OBS_KEYS = [["ee_pos", 3], ["ee_rot6d", 6], ["gripper", 1], ["object_pos", 3]]


def make_episode(rng: np.random.Generator, length: int) -> dict[str, np.ndarray]:
    start = rng.uniform([0.3, -0.3, 0.3], [0.5, 0.3, 0.4])
    obj = rng.uniform([0.4, -0.3, 0.05], [0.7, 0.3, 0.05])
    place = rng.uniform([0.4, -0.3, 0.2], [0.7, 0.3, 0.3])
    k1 = length // 2
    pos = np.zeros((length + 1, 3))
    grip = np.ones(length + 1)
    for k in range(length + 1):
        if k <= k1:
            pos[k] = start + (obj - start) * k / k1
        else:
            pos[k] = obj + (place - obj) * min(1.0, (k - k1) / (length - 1 - k1))
        grip[k] = 0.0 if k1 < k < length else 1.0
    rot6d = np.tile([1.0, 0.0, 0.0, 0.0, -1.0, 0.0], (length + 1, 1))
    objp = np.where(np.arange(length + 1)[:, None] <= k1, obj, pos)
    obs = np.concatenate([pos, rot6d, grip[:, None], objp], axis=1)[:length]
    action = np.concatenate([pos[1:], rot6d[1:], grip[1:, None]], axis=1)
    # gripper events: steps k where the commanded gripper differs from the previous command
    g_cmd = action[:, 9]
    events = [k for k in range(1, length) if g_cmd[k] != g_cmd[k - 1]]
    goal = np.zeros((length, 3))
    for k in range(length):
        nxt = [e for e in events if e > k]
        goal[k] = pos[nxt[0]] if nxt else pos[length - 1]
    return {
        "obs": obs.astype(np.float32),
        "action": action.astype(np.float32),
        "goal": goal.astype(np.float32),
        "ee_pos": pos[:length].astype(np.float32),
    }


def write_synthetic_dataset(
    path: str | Path,
    n_episodes: int = 3,
    length: int = 40,
    cameras: tuple[str, ...] = (),
    image_size: int = 96,
    seed: int = 0,
    task: str = "synthetic",
) -> Path:
    import zarr

    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, length) for _ in range(n_episodes)]
    data = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
    N = data["obs"].shape[0]
    for c in cameras:
        data[f"img_{c}"] = rng.integers(0, 256, (N, image_size, image_size, 3), dtype=np.uint8)
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    for k, v in data.items():
        a = root.create_array(f"data/{k}", shape=v.shape, dtype=v.dtype, chunks=(min(N, 1000),) + v.shape[1:])
        a[:] = v
    ends = np.cumsum([length] * n_episodes).astype(np.int64)
    m = root.create_array("meta/episode_ends", shape=ends.shape, dtype=ends.dtype)
    m[:] = ends
    root.attrs.update(
        {
            "task": task,
            "obs_dim": int(data["obs"].shape[1]),
            "action_dim": 10,
            "dt": 0.1,
            "expert": "synthetic",
            "obstacles": False,
            "obs_keys": OBS_KEYS,
        }
    )
    return Path(path)
