"""Training windows from ``lago collect`` zarr datasets (Diffusion Policy's ReplayBuffer layout).

Layout: ``data/obs`` (N, D_o) f32, ``data/action`` (N, D_a) f32, ``data/goal`` (N, 3) f32,
``data/ee_pos`` (N, 3), optional ``data/img_<camera>`` (N, H, W, 3) u8, ``meta/episode_ends``
(E,) i64 exclusive cumulative ends.

Window for current observation step t of an episode of length L (local indices):
- observations: steps t-T_o+1 .. t, steps before 0 edge-padded with step 0 (pad_before = T_o-1);
- actions (the chunk): steps t .. t+T_p-1, steps past L-1 edge-padded with step L-1;
- the range of t is Diffusion Policy's SequenceSampler range for pad_before = T_o-1 and
  pad_after = T_a-1 (its window starts at t-T_o+1): t in [0, L - T_p + T_o + T_a - 2], clipped
  to L-1. With T_o = 2 this guarantees the T_a executed actions t..t+T_a-1 are real data;
- A^c source: demonstration actions at steps t .. t+delta_max+T_f-1 with a per-step flag
  ``inside`` (step <= L-1); the variant's sampler picks the delay and slices it (variants.py),
  and a slice that leaves the episode is flagged invalid (treated as absent);
- goal label: ``data/goal[t]``;
- auxiliary state (``aux_state``): the task positions of the full observation at the T_o
  observation steps, kept when ``proprio`` removes them from the input. An image policy
  learns to predict them from its per-step features, a training-only loss (variants.py).

Normalization: per-dimension min-max to [-1, 1] (DP's "limits" mode) for obs, action and goal,
fitted on the training episodes. A dimension whose range is below 1e-4 is only recentred
(scale 1), as DP does, so constant dims neither blow up nor get clipped.

Action frame ``ee`` (``action_frame``): the chunk's and the condition's positions are taken
relative to the end-effector position of the newest observation (step t), orientation and
gripper as they are; the goal stays in world coordinates. The normalizer is fitted on the
relative positions of every window, so its range is the chunk's reach (centimetres), not the
workspace's: a millimetre is a larger step of the normalized action. ``world``: absolute, as in
Diffusion Policy's low-dim tasks.

Mode ``rot_identity`` (the paper's Appendix A.1 and DP's robomimic datasets) leaves the rot6d
components of observation and action unscaled: they are unit-vector entries, already in
[-1, 1]. Min-max scaling them turns a component that barely moves in the demonstrations (an
upright cup's tilt entries span a few 1e-3) into a feature scaled by several hundred, so a
tilt the demonstrations never show reads as a huge, out-of-range observation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "Normalizer",
    "ReplayDataset",
    "RANGE_EPS",
    "NORM_MODES",
    "OBS_FEATURES",
    "near_dims",
    "rotation_dims",
    "derive_obs",
    "derived_obs_keys",
    "ACTION_FRAMES",
    "to_action_frame",
    "from_action_frame",
    "aux_state_dims",
]

RANGE_EPS = 1e-4
NORM_MODES = ("limits", "rot_identity")
# rot6d entries of the 10-D action [pos(3), rot6d(6), gripper(1)]
ACTION_ROT_DIMS = tuple(range(3, 9))
OBS_FEATURES = ("absolute", "relative", "pairwise", "near", "proprio")
#: ``near`` features: each difference squashed as tanh(d / NEAR_SCALE) (metres). Min-max scaling
#: spreads a workspace-wide difference over [-1, 1], so a millimetre is ~0.5 % of it; squashed
#: at 1 cm a millimetre near zero is ~10 %, the resolution an insertion's last centimetre needs.
NEAR_SCALE = 0.01
ACTION_FRAMES = ("world", "ee")
#: the robot's own state at the head of every observation (``proprio`` keeps only these)
PROPRIO_KEYS = ("ee_pos", "ee_rot6d", "gripper")


def _task_position(name: str, n: int) -> bool:
    """A 3-D task position that ``relative`` features express relative to the hand."""
    return name.endswith("_pos") and name != "ee_pos" and n == 3


def derive_obs(obs: np.ndarray, obs_keys, mode: str = "absolute") -> np.ndarray:
    """The observation the network sees, from the one the robot sends (``(..., D_o)``).

    ``absolute``: unchanged. ``relative``: every task position (``<name>_pos`` after the
    end-effector prefix) minus the end-effector position is appended, so the error the policy has
    to close (object - hand, target - hand) is an input rather than a difference the network must
    form between two separately normalized coordinates. ``pairwise``: ``relative``, then each
    task position minus each earlier one (the target - object error of a place or an
    insertion: tasks list objects before their targets). ``near``: ``pairwise``, then every one
    of those differences again as ``tanh(d / NEAR_SCALE)`` (millimetre resolution near
    contact, saturated far from it). ``proprio``: the robot's own state only
    (:data:`PROPRIO_KEYS`), no object or target pose: what a robot with cameras and no object
    tracker has besides its images.
    """
    if mode == "absolute":
        return obs
    if mode not in OBS_FEATURES:
        raise ValueError(f"obs_features: expected one of {OBS_FEATURES}, got {mode!r}")
    width = sum(int(n) for _, n in obs_keys)
    if mode == "proprio":  # the full observation, or the robot-state prefix alone (a real robot's)
        w = _proprio_width(obs_keys)
        if obs.shape[-1] not in (w, width):
            raise ValueError(f"obs: {obs.shape[-1]} components, expected {w} (robot state) or {width}")
        return obs[..., :w]
    if width != obs.shape[-1]:
        raise ValueError(f"obs: {obs.shape[-1]} components, but obs_keys describe {width}")
    ee = obs[..., 0:3]
    starts, i = [], 0
    for name, n in obs_keys:
        n = int(n)
        if _task_position(str(name), n):
            starts.append(i)
        i += n
    pos = [obs[..., j : j + 3] for j in starts]
    extra = [p - ee for p in pos]
    if mode in ("pairwise", "near"):
        extra += [pos[b] - pos[a] for a in range(len(pos)) for b in range(a + 1, len(pos))]
    if mode == "near":
        extra += [np.tanh(d / NEAR_SCALE) for d in extra]
    return np.concatenate([obs, *extra], axis=-1).astype(obs.dtype, copy=False)


def aux_state_dims(obs_keys) -> list[int]:
    """Indices of the task positions (objects, targets) in the observation the robot sends:
    the state an image policy's auxiliary head learns to read from its images (training only)."""
    dims, i = [], 0
    for name, n in obs_keys:
        n = int(n)
        if _task_position(str(name), n):
            dims += list(range(i, i + n))
        i += n
    return dims


def _check_frame(frame: str) -> None:
    if frame not in ACTION_FRAMES:
        raise ValueError(f"action_frame: expected one of {ACTION_FRAMES}, got {frame!r}")


def _move_positions(actions: np.ndarray, ee: np.ndarray, frame: str, sign: float) -> np.ndarray:
    _check_frame(frame)
    if frame == "world":
        return actions
    out = np.array(actions, copy=True)
    out[..., :3] += sign * np.asarray(ee, dtype=out.dtype)[..., None, :]
    return out


def to_action_frame(actions: np.ndarray, ee: np.ndarray, frame: str) -> np.ndarray:
    """Actions ``(..., T, D_a)`` in ``frame``: ``ee`` subtracts the end-effector position
    ``ee`` ``(..., 3)`` (the newest observation's) from their positions; ``world`` leaves them."""
    return _move_positions(actions, ee, frame, -1.0)


def from_action_frame(actions: np.ndarray, ee: np.ndarray, frame: str) -> np.ndarray:
    """The inverse of :func:`to_action_frame`: world-frame actions."""
    return _move_positions(actions, ee, frame, 1.0)


def _proprio_width(obs_keys) -> int:
    """Width of the leading robot-state keys; the observation must begin with all of them."""
    names = [str(k) for k, _ in obs_keys[: len(PROPRIO_KEYS)]]
    if tuple(names) != PROPRIO_KEYS:
        raise ValueError(f"obs_features 'proprio': the observation must begin with {PROPRIO_KEYS}, got {names}")
    return sum(int(n) for _, n in obs_keys[: len(PROPRIO_KEYS)])


def derived_obs_keys(obs_keys, mode: str = "absolute") -> list[tuple[str, int]]:
    """The layout of :func:`derive_obs`'s output: ``obs_keys``, then ``<name>_rel`` per task
    position, then (``pairwise``, ``near``) ``<later>-<earlier>`` per pair of them, then
    (``near``) ``<difference>_near`` per difference."""
    keys = [(str(k), int(n)) for k, n in obs_keys]
    if mode == "proprio":
        _proprio_width(keys)
        return keys[: len(PROPRIO_KEYS)]
    task = [k for k, n in keys if _task_position(k, n)]
    diffs = []
    if mode in ("relative", "pairwise", "near"):
        diffs += [(f"{k}_rel", 3) for k in task]
    if mode in ("pairwise", "near"):
        diffs += [(f"{task[b]}-{task[a]}", 3) for a in range(len(task)) for b in range(a + 1, len(task))]
    if mode == "near":
        diffs += [(f"{k}_near", n) for k, n in diffs]
    return keys + diffs


def _dims_ending(obs_keys, suffix: str) -> list[int]:
    dims, i = [], 0
    for name, n in obs_keys:
        if str(name).endswith(suffix):
            dims += list(range(i, i + int(n)))
        i += int(n)
    return dims


def near_dims(obs_keys) -> list[int]:
    """Indices of the squashed ``near`` features (``*_near``) in a derived observation layout."""
    return _dims_ending(obs_keys, "_near")


def rotation_dims(obs_keys) -> list[int]:
    """Indices of the rot6d components in an observation laid out by ``obs_keys``
    (``[(name, size), ...]``, the dataset's ``obs_keys`` attribute)."""
    return _dims_ending(obs_keys, "rot6d")


@dataclass
class _Affine:
    scale: np.ndarray
    offset: np.ndarray


class Normalizer:
    """Per-key affine maps x_n = x * scale + offset (min-max to [-1, 1])."""

    def __init__(self, params: dict[str, _Affine] | None = None):
        self.params: dict[str, _Affine] = dict(params or {})

    @staticmethod
    def _fit_one(x: np.ndarray, identity: Sequence[int] = ()) -> _Affine:
        x = np.asarray(x, dtype=np.float64).reshape(-1, x.shape[-1])
        if x.shape[0] == 0:
            raise ValueError("cannot fit a normalizer on an empty array")
        lo, hi = x.min(axis=0), x.max(axis=0)
        rng = hi - lo
        const = rng < RANGE_EPS
        scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, rng))
        offset = np.where(const, -(lo + hi) / 2.0, -1.0 - scale * lo)
        idx = list(identity)
        scale[idx], offset[idx] = 1.0, 0.0
        return _Affine(scale.astype(np.float32), offset.astype(np.float32))

    @classmethod
    def fit(cls, arrays: dict[str, np.ndarray], identity: dict[str, Sequence[int]] | None = None) -> "Normalizer":
        """Min-max per dimension; the dimensions listed in ``identity[key]`` are left as they are."""
        identity = identity or {}
        return cls({k: cls._fit_one(v, identity.get(k, ())) for k, v in arrays.items()})

    def __contains__(self, key: str) -> bool:
        return key in self.params

    def normalize(self, key: str, x):
        p = self.params[key]
        return x * _like(p.scale, x) + _like(p.offset, x)

    def unnormalize(self, key: str, x):
        p = self.params[key]
        return (x - _like(p.offset, x)) / _like(p.scale, x)

    def to_json(self) -> dict:
        return {k: {"scale": p.scale.tolist(), "offset": p.offset.tolist()} for k, p in self.params.items()}

    @classmethod
    def from_json(cls, d: dict) -> "Normalizer":
        return cls(
            {
                k: _Affine(np.asarray(v["scale"], dtype=np.float32), np.asarray(v["offset"], dtype=np.float32))
                for k, v in d.items()
            }
        )

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "Normalizer":
        return cls.from_json(json.loads(Path(path).read_text()))


def _like(a: np.ndarray, x):
    """Cast a numpy parameter to x's kind (numpy array or torch tensor) without importing torch here."""
    if isinstance(x, np.ndarray):
        return a.astype(x.dtype, copy=False)
    import torch  # local: dataset code stays usable without torch for inspection

    return torch.as_tensor(a, dtype=x.dtype, device=x.device)


class ReplayDataset:
    """In-memory window sampler over a zarr replay buffer (see module docstring for indexing)."""

    def __init__(
        self,
        path: str | Path,
        n_obs_steps: int = 2,
        horizon: int = 16,
        n_action_steps: int = 8,
        n_future_steps: int = 4,
        delta_max: int = 4,
        cameras: Sequence[str] = (),
        episodes: Sequence[int] | None = None,
        obs_features: str = "absolute",
        action_frame: str = "world",
        aux_state: bool = False,
    ):
        import zarr

        _check_frame(action_frame)
        self.action_frame = action_frame

        for name, v in (
            ("n_obs_steps", n_obs_steps),
            ("horizon", horizon),
            ("n_action_steps", n_action_steps),
            ("n_future_steps", n_future_steps),
        ):
            if v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        if delta_max < 0:
            raise ValueError(f"delta_max must be >= 0, got {delta_max}")
        if not Path(path).exists():
            raise ValueError(f"data: no dataset at {path}")
        root = zarr.open_group(str(path), mode="r")
        self.attrs = dict(root.attrs)
        data = root["data"]
        keys = set(data.keys())
        for k in ("obs", "action", "goal"):
            if k not in keys:
                raise ValueError(f"data: dataset {path} has no data/{k}")
        keys0 = [str(k) for k, _ in self.attrs.get("obs_keys", [])[:1]]
        if action_frame == "ee" and keys0 and keys0 != ["ee_pos"]:
            raise ValueError(
                f"action_frame: 'ee' needs observations that begin with ee_pos, {path} begins with {keys0}"
            )
        self.obs = np.asarray(data["obs"][:], dtype=np.float32)
        self.aux = None
        if aux_state:
            dims = aux_state_dims(self.attrs.get("obs_keys", []))
            if not dims:
                raise ValueError(f"aux_state: dataset {path} lists no task positions in its obs_keys")
            self.aux = self.obs[:, dims].copy()
        self.obs_features = obs_features
        if obs_features != "absolute":
            if "obs_keys" not in self.attrs:
                raise ValueError(f"obs_features: {obs_features} needs the dataset's obs_keys attribute")
            self.obs = derive_obs(self.obs, self.attrs["obs_keys"], obs_features)
        self.action = np.asarray(data["action"][:], dtype=np.float32)
        self.goal = np.asarray(data["goal"][:], dtype=np.float32)
        self.cameras = tuple(cameras)
        self.images = {}
        for c in self.cameras:
            if f"img_{c}" not in keys:
                raise ValueError(f"cameras: dataset {path} has no data/img_{c}")
            self.images[c] = np.asarray(data[f"img_{c}"][:], dtype=np.uint8)
        ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
        N = self.obs.shape[0]
        if self.action.shape[0] != N or self.goal.shape[0] != N or (len(ends) and ends[-1] != N):
            raise ValueError("data: arrays and meta/episode_ends disagree on the number of steps")
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        self.episode_starts, self.episode_ends = starts, ends
        self.n_obs_steps, self.horizon = n_obs_steps, horizon
        self.n_action_steps, self.n_future_steps, self.delta_max = n_action_steps, n_future_steps, delta_max
        ep_ids = range(len(ends)) if episodes is None else list(episodes)
        bad = [e for e in ep_ids if not 0 <= int(e) < len(ends)]
        if bad:
            raise ValueError(f"episodes: {path} has {len(ends)} episodes; no episode {bad[0]}")
        t_list, s_list, e_list = [], [], []
        for ei in ep_ids:
            s, e = int(starts[ei]), int(ends[ei])
            L = e - s
            if L <= 0:
                continue
            t_max = min(L - 1, L - horizon + n_obs_steps + n_action_steps - 2)
            t_max = max(t_max, 0)
            t_loc = np.arange(t_max + 1)
            t_list.append(s + t_loc)
            s_list.append(np.full(t_loc.shape, s))
            e_list.append(np.full(t_loc.shape, e))
        if not t_list:
            raise ValueError(f"data: no usable episodes in {path}")
        self.idx_t = np.concatenate(t_list)
        self.idx_start = np.concatenate(s_list)
        self.idx_end = np.concatenate(e_list)
        self.train_episodes = list(ep_ids)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    def __len__(self) -> int:
        return int(self.idx_t.shape[0])

    def fit_normalizer(self, mode: str) -> Normalizer:
        """Fit on the training episodes; ``mode`` is one of NORM_MODES (module docstring; the
        training default is TrainConfig.norm)."""
        if mode not in NORM_MODES:
            raise ValueError(f"norm: expected one of {NORM_MODES}, got {mode!r}")
        rows = np.concatenate([np.arange(self.episode_starts[e], self.episode_ends[e]) for e in self.train_episodes])
        identity = {}
        if mode == "rot_identity":
            if "obs_keys" not in self.attrs:
                raise ValueError("norm: rot_identity needs the dataset's obs_keys attribute")
            keys = derived_obs_keys(self.attrs["obs_keys"], self.obs_features)
            identity = {"obs": rotation_dims(keys), "action": list(ACTION_ROT_DIMS)}
        if self.obs_features == "near":
            # squashed features are in [-1, 1] by construction; min-max would blow up the ones
            # the data holds saturated (hole - peg height: always below -1 cm, tanh -1)
            keys = derived_obs_keys(self.attrs["obs_keys"], self.obs_features)
            identity["obs"] = sorted(set(identity.get("obs", [])) | set(near_dims(keys)))
        action = self.action[rows]
        if self.action_frame != "world":
            # every position a window can hold relative to its step's hand: the chunk and the
            # condition's source, edge-padded at the episode's end as get_batch pads them
            last = np.concatenate(
                [
                    np.full(self.episode_ends[e] - self.episode_starts[e], self.episode_ends[e] - 1)
                    for e in self.train_episodes
                ]
            )
            k = np.arange(max(self.horizon, self.delta_max + self.n_future_steps))
            win = self.action[np.minimum(rows[:, None] + k[None], last[:, None])]
            action = to_action_frame(win, self.obs[rows, 0:3], self.action_frame).reshape(-1, self.action.shape[1])
        arrays = {"obs": self.obs[rows], "action": action, "goal": self.goal[rows]}
        if self.aux is not None:
            arrays["aux"] = self.aux[rows]
        return Normalizer.fit(arrays, identity)

    @property
    def aux_dim(self) -> int:
        return 0 if self.aux is None else int(self.aux.shape[1])

    def get_batch(self, idx: np.ndarray, normalizer: Normalizer | None = None) -> dict[str, np.ndarray]:
        """Windows for dataset indices ``idx`` (B,). Keys: obs (B,T_o,D_o), action (B,T_p,D_a),
        ac_src (B,delta_max+T_f,D_a), ac_src_inside (B,delta_max+T_f) bool, goal (B,3),
        t (B,) global step, img_<cam> (B,T_o,H,W,3) u8, aux (B,T_o,A) with ``aux_state``.
        Normalized if a normalizer is given."""
        idx = np.asarray(idx, dtype=np.int64)
        t = self.idx_t[idx][:, None]
        s = self.idx_start[idx][:, None]
        last = self.idx_end[idx][:, None] - 1
        obs_steps = np.maximum(t + np.arange(-self.n_obs_steps + 1, 1)[None], s)
        act_steps = np.minimum(t + np.arange(self.horizon)[None], last)
        ac_raw = t + np.arange(self.delta_max + self.n_future_steps)[None]
        out = {
            "obs": self.obs[obs_steps],
            "action": self.action[act_steps],
            "ac_src": self.action[np.minimum(ac_raw, last)],
            "ac_src_inside": ac_raw <= last,
            "goal": self.goal[t[:, 0]],
            "t": t[:, 0].copy(),
        }
        if self.action_frame != "world":
            ee = self.obs[t[:, 0], 0:3]  # the newest observation's hand
            out["action"] = to_action_frame(out["action"], ee, self.action_frame)
            out["ac_src"] = to_action_frame(out["ac_src"], ee, self.action_frame)
        for c, arr in self.images.items():
            out[f"img_{c}"] = arr[obs_steps]
        if self.aux is not None:
            out["aux"] = self.aux[obs_steps]
        if normalizer is not None:
            out["obs"] = normalizer.normalize("obs", out["obs"])
            if "aux" in out:
                out["aux"] = normalizer.normalize("aux", out["aux"])
            out["action"] = normalizer.normalize("action", out["action"])
            out["ac_src"] = normalizer.normalize("action", out["ac_src"])
            out["goal"] = normalizer.normalize("goal", out["goal"])
        return out
