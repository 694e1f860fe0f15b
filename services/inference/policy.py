"""Load a trained checkpoint and predict action chunks (pure: arrays in, arrays out).

    policy = Policy.load("checkpoints/pick_place/la_cfg")          # run dir or ckpt dir
    actions, goal = policy.predict(obs_hist, future_actions, w=1.0, seed=0)

``actions`` (T_p, D_a) are unnormalized actions for steps t .. t+T_p-1 where t is the step of
the newest observation; ``goal`` (3,) is the predicted goal position (metres). For ``dp`` the
future-action condition is ignored (the variant has none). The observation/condition encoding
runs once per chunk; each DDIM step only runs the U-Net.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from .dataset import Normalizer, derive_obs, from_action_frame, to_action_frame
from .diffusion import DDIM_STEPS, DDIMSampler, DDPMSchedule, sample_actions
from .model import ModelConfig, PolicyNet, count_params, resolve_device

__all__ = ["Policy", "resolve_checkpoint"]


def resolve_checkpoint(path: str | Path) -> Path:
    p = Path(path)
    if (p / "config.json").exists():
        return p
    latest = p / "latest.json"
    if latest.exists():
        d = p / json.loads(latest.read_text())["checkpoint"]
        if (d / "config.json").exists():
            return d
    raise ValueError(f"path: no checkpoint (config.json or latest.json) at {p}")


class Policy:
    """A loaded policy: network (EMA weights), normalizer, DDIM sampler."""

    def __init__(
        self,
        net: PolicyNet,
        normalizer: Normalizer,
        num_train_timesteps: int = DDPMSchedule.num_train_steps,
        num_inference_steps: int = DDIM_STEPS,
        device: str | torch.device = "cpu",
        model_id: str = "",
    ):
        for k in ("obs", "action", "goal"):
            if k not in normalizer:
                raise ValueError(f"normalizer: missing key {k!r}")
        self.device = resolve_device(device)
        self.net = net.to(self.device).eval()
        self.cfg: ModelConfig = net.cfg
        self.normalizer = normalizer
        self.schedule = DDPMSchedule(num_train_timesteps)
        self.sampler = DDIMSampler(self.schedule, num_inference_steps)
        self.model_id = model_id
        self._samplers = {num_inference_steps: self.sampler}

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "auto") -> "Policy":
        """Load from a checkpoint directory, or from a run directory (uses its latest.json)."""
        ck = resolve_checkpoint(path)
        cfg = json.loads((ck / "config.json").read_text())
        model_cfg = ModelConfig.from_json(cfg["model"])
        net = PolicyNet(model_cfg)
        state = load_file(str(ck / "model.safetensors"))
        missing, unexpected = net.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"path: weights in {ck} do not match the config (missing {missing[:3]}, unexpected {unexpected[:3]})"
            )
        normalizer = Normalizer.load(ck / "normalizer.json")
        return cls(
            net,
            normalizer,
            int(cfg.get("num_train_timesteps", DDPMSchedule.num_train_steps)),
            int(cfg.get("num_inference_steps", DDIM_STEPS)),
            device,
            model_id=f"{model_cfg.variant}:{ck.parent.name}/{ck.name}",
        )

    # ------------------------------------------------------------------ properties
    @property
    def variant(self) -> str:
        return self.cfg.variant

    @property
    def obs_dim(self) -> int:
        """Width of the observation a request carries."""
        return self.cfg.input_obs_dim

    @property
    def action_dim(self) -> int:
        return self.cfg.action_dim

    @property
    def obs_features(self) -> str:
        return self.cfg.obs_features

    def derive(self, obs: np.ndarray) -> np.ndarray:
        """The observation features the network sees (and the normalizer's "obs" key expects)."""
        return derive_obs(obs, self.cfg.obs_keys, self.cfg.obs_features)

    @property
    def n_obs_steps(self) -> int:
        return self.cfg.n_obs_steps

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    @property
    def n_future_steps(self) -> int:
        return self.cfg.n_future_steps

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.cfg.cameras

    @property
    def params(self) -> int:
        return count_params(self.net)

    # ------------------------------------------------------------------ checks
    def _check_array(self, name: str, x, shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
        try:
            a = np.asarray(x)
        except Exception as e:  # noqa: BLE001 - any conversion failure is a bad argument
            raise ValueError(f"{name}: not an array ({e})") from None
        if a.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
        if dtype == np.uint8:
            if a.dtype != np.uint8:
                raise ValueError(f"{name}: expected dtype uint8, got {a.dtype}")
            return a
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"{name}: expected a real numeric array, got dtype {a.dtype}")
        a = a.astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        return a

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def predict(
        self,
        obs_hist,
        future_actions=None,
        w: float = 1.0,
        seed: int | None = None,
        images: dict | None = None,
        num_steps: int | None = None,
        mode: str = "batched",
    ) -> tuple[np.ndarray, np.ndarray]:
        """One chunk. obs_hist (T_o, D_o); future_actions (T_f, D_a) or None (absent); images
        {camera: (T_o, H, W, 3) uint8} for image checkpoints. Returns (actions (T_p, D_a),
        goal (3,)) unnormalized float32. ``mode`` "naive" runs CFG as two forwards (reference)."""
        c = self.cfg
        if c.obs_features == "proprio":  # reads the robot-state prefix of whatever the robot sends
            a = np.asarray(obs_hist)
            if a.ndim == 2 and a.shape[1] > c.input_obs_dim:
                obs_hist = a[:, : c.input_obs_dim]
        obs = self._check_array("obs_hist", obs_hist, (c.n_obs_steps, c.input_obs_dim))
        obs = derive_obs(obs, c.obs_keys, c.obs_features)
        try:
            w = float(w)
        except (TypeError, ValueError):
            raise ValueError(f"w: expected a number, got {w!r}") from None
        if not math.isfinite(w):
            raise ValueError(f"w: must be finite, got {w}")
        ac = None
        if future_actions is not None and c.uses_condition:
            ac = self._check_array("future_actions", future_actions, (c.n_future_steps, c.action_dim))
        elif future_actions is not None:
            self._check_array("future_actions", future_actions, (c.n_future_steps, c.action_dim))
        imgs_t = None
        if c.cameras:
            if images is None:
                raise ValueError(f"images: this checkpoint needs cameras {list(c.cameras)}")
            if not isinstance(images, dict):
                raise ValueError("images: expected a dict camera -> (T_o, H, W, 3) uint8")
            extra = set(images) - set(c.cameras)
            if extra:
                raise ValueError(f"images: unknown cameras {sorted(extra)}; expected {list(c.cameras)}")
            imgs_t = {}
            for cam in c.cameras:
                if cam not in images:
                    raise ValueError(f"images: missing camera {cam!r}")
                a = self._check_array(f"images[{cam}]", images[cam], (c.n_obs_steps, *c.image_size, 3), np.uint8)
                imgs_t[cam] = torch.from_numpy(np.ascontiguousarray(a))[None].to(self.device)
        elif images:
            raise ValueError("images: this checkpoint is low-dim only; pass images=None")
        if num_steps is None:
            sampler = self.sampler
        else:
            if num_steps not in self._samplers:
                self._samplers[num_steps] = DDIMSampler(self.schedule, int(num_steps))
            sampler = self._samplers[num_steps]

        dev = self.device
        obs_n = torch.from_numpy(self.normalizer.normalize("obs", obs))[None].to(dev)
        feat = self.net.obs_features(obs_n, imgs_t)
        uncond = None
        ee = obs[-1, 0:3]  # the hand of the newest observation: the "ee" action frame's origin
        if c.uses_condition and ac is not None:
            ac = to_action_frame(ac, ee, c.action_frame)
            ac_n = torch.from_numpy(self.normalizer.normalize("action", ac))[None].to(dev)
            cond = self.net.encode(feat, ac_n, torch.ones(1, device=dev))
            if w != 1.0:  # the unconditional half is only needed when guidance mixes the two
                uncond = self.net.encode(feat, None)
        else:
            # dp, or no condition given: the (unconditional) model's prediction is the answer
            cond = self.net.encode(feat, None)
        gen = torch.Generator().manual_seed(int(seed)) if seed is not None else None
        noise = torch.randn((1, c.horizon, c.action_dim), generator=gen).to(dev)
        x0, goal = sample_actions(self.net.unet, sampler, noise, cond, uncond, w, mode)
        actions = self.normalizer.unnormalize("action", x0[0].float().cpu().numpy())
        actions = from_action_frame(actions, ee, c.action_frame)
        goal = self.normalizer.unnormalize("goal", goal[0].float().cpu().numpy())
        return actions.astype(np.float32), goal.astype(np.float32)
