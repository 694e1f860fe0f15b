"""A fast deterministic baseline on the diffusion policies' own data, to tell a data or
observation problem from a diffusion problem.

An MLP regresses the T_p-step normalized action chunk from the T_o normalized observations (MSE),
on the same windows, normalizer and chunking as ``lago train``; it trains in minutes on one core.
If it also fails closed loop, the demonstrations or the observation are at fault, not diffusion.
Its ``predict`` has the :class:`services.inference.policy.Policy` signature, so the closed-loop
check of :mod:`lago.eval.policy_check` runs it unchanged.

    python -m lago.eval.bc_baseline --data data/cup_transfer --steps 4000 --episodes 20
    python -m lago.eval.bc_baseline --data data/cup_transfer --train-episodes 5 --episodes 5 --seed 0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import nn

from common.config import DEFAULT_TIMING
from lago.eval.policy_check import HELD_OUT_SEED
from services.inference.dataset import (
    ACTION_FRAMES,
    NORM_MODES,
    OBS_FEATURES,
    Normalizer,
    ReplayDataset,
    derive_obs,
    from_action_frame,
)
from services.inference.model import ModelConfig
from services.inference.train import TrainConfig

__all__ = ["RegressorConfig", "RegressorPolicy", "train_regressor", "main"]


@dataclass
class RegressorConfig:
    n_obs_steps: int = ModelConfig.n_obs_steps
    horizon: int = ModelConfig.horizon
    hidden: int = 512
    depth: int = 3
    steps: int = 4000
    batch: int = 256
    lr: float = 1e-3
    # the policies' own training defaults, so the baseline sees what they see
    norm: str = TrainConfig.norm
    obs_features: str = TrainConfig.obs_features
    action_frame: str = TrainConfig.action_frame
    seed: int = 0


class RegressorPolicy:
    """MLP chunk regressor with the Policy.predict interface (the condition is ignored)."""

    def __init__(
        self, net: nn.Module, normalizer: Normalizer, cfg: RegressorConfig, obs_dim: int, action_dim: int, obs_keys=()
    ):
        self.net, self.normalizer, self.rcfg = net.eval(), normalizer, cfg
        self.obs_dim, self.action_dim, self.obs_keys = obs_dim, action_dim, obs_keys

    @property
    def obs_features(self) -> str:
        return self.rcfg.obs_features

    def derive(self, obs: np.ndarray) -> np.ndarray:
        return derive_obs(obs, self.obs_keys, self.rcfg.obs_features)

    @property
    def n_obs_steps(self) -> int:
        return self.rcfg.n_obs_steps

    @property
    def horizon(self) -> int:
        return self.rcfg.horizon

    @torch.inference_mode()
    def predict(self, obs_hist, future_actions=None, w: float = 1.0, seed: int | None = None, **_):
        obs = np.asarray(obs_hist, dtype=np.float32)
        if obs.shape != (self.n_obs_steps, self.obs_dim) or not np.all(np.isfinite(obs)):
            raise ValueError(f"obs_hist: expected finite ({self.n_obs_steps}, {self.obs_dim}), got {obs.shape}")
        obs = self.derive(obs)
        x = torch.from_numpy(self.normalizer.normalize("obs", obs).reshape(1, -1))
        a = self.net(x).reshape(self.horizon, self.action_dim).numpy()
        a = from_action_frame(self.normalizer.unnormalize("action", a), obs[-1, 0:3], self.rcfg.action_frame)
        return a.astype(np.float32), np.zeros(3, np.float32)


def _mlp(d_in: int, d_out: int, hidden: int, depth: int) -> nn.Module:
    layers, d = [], d_in
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.Mish()]
        d = hidden
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)


def train_regressor(
    data: str, cfg: RegressorConfig, episodes: Sequence[int] | None = None, progress: bool = False
) -> tuple[RegressorPolicy, dict]:
    """Train on the windows of ``data`` (optionally only ``episodes``); returns the policy and stats."""
    torch.manual_seed(cfg.seed)
    ds = ReplayDataset(
        data,
        cfg.n_obs_steps,
        cfg.horizon,
        n_action_steps=8,
        episodes=episodes,
        obs_features=cfg.obs_features,
        action_frame=cfg.action_frame,
    )
    raw_dim = int(ds.attrs.get("obs_dim", ds.obs_dim))
    normalizer = ds.fit_normalizer(cfg.norm)
    net = _mlp(cfg.n_obs_steps * ds.obs_dim, cfg.horizon * ds.action_dim, cfg.hidden, cfg.depth)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-6)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1))
    rng = np.random.default_rng(cfg.seed)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="train regressor", file=sys.stderr, dynamic_ncols=True)
    t0, loss = time.monotonic(), float("nan")
    first = loss
    net.train()
    for step in range(cfg.steps):
        b = ds.get_batch(rng.integers(0, len(ds), cfg.batch), normalizer)
        x = torch.from_numpy(b["obs"].reshape(cfg.batch, -1))
        y = torch.from_numpy(b["action"].reshape(cfg.batch, -1))
        l = nn.functional.mse_loss(net(x), y)
        opt.zero_grad(set_to_none=True)
        l.backward()
        opt.step()
        sched.step()
        loss = float(l.detach())
        if step == 0:
            first = loss
        if bar is not None:
            bar.update(1)
            if step % 100 == 0:
                bar.set_postfix(loss=f"{loss:.4f}")
    if bar is not None:
        bar.close()
    stats = {
        "steps": cfg.steps,
        "first_loss": first,
        "final_loss": loss,
        "train_s": round(time.monotonic() - t0, 1),
        "windows": len(ds),
        "episodes": len(ds.train_episodes),
        "norm": cfg.norm,
        "obs_features": cfg.obs_features,
        "action_frame": cfg.action_frame,
    }
    return RegressorPolicy(net, normalizer, cfg, raw_dim, ds.action_dim, ds.attrs.get("obs_keys", ())), stats


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lago.eval.bc_baseline", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a `lago collect` dataset")
    p.add_argument("--task", default=None, help="task for the closed-loop check (default: the dataset's)")
    p.add_argument("--steps", type=int, default=RegressorConfig.steps)
    p.add_argument("--batch", type=int, default=RegressorConfig.batch)
    p.add_argument("--hidden", type=int, default=RegressorConfig.hidden)
    p.add_argument("--lr", type=float, default=RegressorConfig.lr)
    p.add_argument("--norm", choices=NORM_MODES, default=RegressorConfig.norm, help="normalization mode")
    p.add_argument(
        "--obs-features",
        choices=OBS_FEATURES,
        default=RegressorConfig.obs_features,
        help="observation features (lago train --help)",
    )
    p.add_argument(
        "--action-frame",
        choices=ACTION_FRAMES,
        default=RegressorConfig.action_frame,
        help="action positions in world coordinates or relative to the hand (lago train --help)",
    )
    p.add_argument(
        "--train-episodes",
        type=int,
        default=0,
        help="train on the first N demonstrations only (0: all); for the overfit check",
    )
    p.add_argument("--episodes", type=int, default=10, help="closed-loop rollouts (0: skip)")
    p.add_argument(
        "--seed", type=int, default=HELD_OUT_SEED, help="closed loop: seed of the first episode (default %(default)s)"
    )
    p.add_argument(
        "--t-a",
        type=int,
        default=DEFAULT_TIMING.T_a,
        help="closed loop: actions executed per chunk (default %(default)s)",
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    import zarr

    from lago.eval.policy_check import closed_loop

    torch.set_num_threads(1)
    cfg = RegressorConfig(
        steps=args.steps,
        batch=args.batch,
        hidden=args.hidden,
        lr=args.lr,
        norm=args.norm,
        obs_features=args.obs_features,
        action_frame=args.action_frame,
    )
    eps = list(range(args.train_episodes)) if args.train_episodes > 0 else None
    policy, stats = train_regressor(args.data, cfg, eps, progress=not args.no_progress)
    out = {"data": args.data, "train": stats}
    task = args.task or str(zarr.open_group(args.data, mode="r").attrs["task"])
    if args.episodes:
        out["closed_loop"] = closed_loop(
            policy, task, args.episodes, seed=args.seed, T_a=args.t_a, progress=not args.no_progress
        )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
