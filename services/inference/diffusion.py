"""DDPM training schedule, DDIM sampler and classifier-free guidance (own implementation).

Schedule (Diffusion Policy's settings): 100 training steps, ``squaredcos_cap_v2`` betas
(Nichol & Dhariwal's cosine alpha-bar, each beta capped at 0.999), epsilon prediction,
predicted x0 clipped to [-1, 1].

DDIM (Song et al. 2021, eq. 12 with sigma = 0, i.e. eta = 0), with diffusers' conventions:
- timestep spacing "leading": ratio = N_train // n_steps, timesteps = [k * ratio for k in
  reversed(range(n_steps))] -> for 100/8: [84, 72, 60, 48, 36, 24, 12, 0];
- the step from t goes to t_prev = t - ratio; for t_prev < 0 alpha_bar_prev = 1
  (``set_alpha_to_one``), so the last step returns the (clipped) x0 prediction;
- x0 is clipped, the epsilon used for the direction term is the model's (not recomputed from the
  clipped x0, diffusers' default ``use_clipped_model_output=False``).

CFG: eps_hat = eps_u + w (eps_c - eps_u). With w == 1 only the conditional pass runs; otherwise
both run as one forward of batch 2B (conditional half first). The goal prediction is taken
from the model output at the last denoising step and combined with the same weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["DDPMSchedule", "DDIMSampler", "DDIM_STEPS", "cosine_betas", "sample_actions"]

#: DDIM denoising steps at inference (training, the policy and the service default to it)
DDIM_STEPS = 8


def cosine_betas(n: int, max_beta: float = 0.999) -> np.ndarray:
    """``squaredcos_cap_v2``: beta_i = min(1 - abar((i+1)/n) / abar(i/n), max_beta)."""

    def abar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1.0 - abar((i + 1) / n) / abar(i / n), max_beta) for i in range(n)], dtype=np.float64)


@dataclass
class DDPMSchedule:
    num_train_steps: int = 100

    def __post_init__(self) -> None:
        if self.num_train_steps < 2:
            raise ValueError("num_train_steps must be >= 2")
        self.betas = cosine_betas(self.num_train_steps)
        self.alphas_cumprod = np.cumprod(1.0 - self.betas)
        self._abar_t = torch.tensor(self.alphas_cumprod, dtype=torch.float32)

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x0) = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps, t: (B,) int."""
        ab = self._abar_t.to(x0.device)[t].reshape(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * eps


class DDIMSampler:
    """Deterministic DDIM (eta = 0) over a :class:`DDPMSchedule`."""

    def __init__(
        self, schedule: DDPMSchedule, num_steps: int = DDIM_STEPS, clip_sample: bool = True, clip_range: float = 1.0
    ):
        n = schedule.num_train_steps
        if not 1 <= num_steps <= n:
            raise ValueError(f"num_steps must be in [1, {n}], got {num_steps}")
        self.schedule = schedule
        self.num_steps = num_steps
        self.clip_sample = clip_sample
        self.clip_range = clip_range
        ratio = n // num_steps
        self.ratio = ratio
        self.timesteps = [k * ratio for k in reversed(range(num_steps))]
        ac = schedule.alphas_cumprod
        # per-step scalars as python floats: no device transfers inside the loop
        self._coef = []
        for t in self.timesteps:
            tp = t - ratio
            a_t = float(ac[t])
            a_p = float(ac[tp]) if tp >= 0 else 1.0
            self._coef.append((t, tp, a_t, a_p))

    def step(self, x: torch.Tensor, eps: torch.Tensor, index: int) -> torch.Tensor:
        """One DDIM update from ``self.timesteps[index]`` to the previous timestep."""
        _, _, a_t, a_p = self._coef[index]
        x0 = (x - math.sqrt(1.0 - a_t) * eps) / math.sqrt(a_t)
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_range, self.clip_range)
        return math.sqrt(a_p) * x0 + math.sqrt(1.0 - a_p) * eps


def sample_actions(
    unet: torch.nn.Module,
    sampler: DDIMSampler,
    noise: torch.Tensor,
    cond: torch.Tensor,
    uncond: torch.Tensor | None = None,
    w: float = 1.0,
    mode: str = "batched",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run DDIM from ``noise`` (B, T, D_a) with CFG; returns (x0 (B, T, D_a), goal (B, 3)).

    ``cond`` / ``uncond`` are global conditions (B, G) computed once per chunk. ``uncond`` is
    ignored when w == 1 (only the conditional pass runs). ``mode``: "batched" = one forward of
    batch 2B per step; "naive" = two forwards of batch B per step (reference / benchmark).
    """
    if mode not in ("batched", "naive"):
        raise ValueError(f"mode must be 'batched' or 'naive', got {mode!r}")
    if not math.isfinite(w):
        raise ValueError(f"w must be finite, got {w}")
    guided = uncond is not None and w != 1.0
    B = noise.shape[0]
    x = noise
    goal = None
    if not guided:
        prep = unet.prepare_global(cond)
        for i, t in enumerate(sampler.timesteps):
            eps, goal = unet(x, t, prepared=prep)
            x = sampler.step(x, eps, i)
        return x, goal
    if mode == "batched":
        prep = unet.prepare_global(torch.cat([cond, uncond], dim=0))
        for i, t in enumerate(sampler.timesteps):
            out, g = unet(torch.cat([x, x], dim=0), t, prepared=prep)
            eps_c, eps_u = out[:B], out[B:]
            eps = eps_u + w * (eps_c - eps_u)
            goal = g[B:] + w * (g[:B] - g[B:])
            x = sampler.step(x, eps, i)
        return x, goal
    prep_c = unet.prepare_global(cond)
    prep_u = unet.prepare_global(uncond)
    for i, t in enumerate(sampler.timesteps):
        eps_c, g_c = unet(x, t, prepared=prep_c)
        eps_u, g_u = unet(x, t, prepared=prep_u)
        eps = eps_u + w * (eps_c - eps_u)
        goal = g_u + w * (g_c - g_u)
        x = sampler.step(x, eps, i)
    return x, goal
