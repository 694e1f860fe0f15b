"""Policy variants and the latency-aware CFG training step (paper Algorithm 1).

Variants:
- ``dp``:     Diffusion Policy, no future-action condition.
- ``sail``:   A^c concatenated into each of the T_o per-step observation features (SAIL's
              interface), aligned (delta = 0), CFG dropout.
- ``cfg``:    A^c as a separate condition (embedded once, joined to the global condition),
              aligned (delta = 0), CFG dropout.
- ``la_cfg``: as ``cfg`` plus delay randomization delta ~ P_delta.

A^c for a training window whose current observation step is t (episode-local, length L):
at deployment A^c_t holds the T_f actions the previous chunk planned for steps t..t+T_f-1. In
training those come from the demonstration, shifted by a random delay (Algorithm 1):

    A^c_t[k] = a_{t + delta + k},  k = 0 .. T_f-1,   delta ~ P_delta (la_cfg) or delta = 0

i.e. ``ac_src[:, delta : delta + T_f]`` of the dataset window (ac_src[j] = a_{t+j}). The slice is
valid only if t + delta + T_f - 1 <= L - 1; otherwise it is marked absent (flag 0, zeros).

Choices (the paper states neither value):
- ``p_drop = 0.2``: the probability of replacing A^c with the absent condition (0 plus flag 0).
  Open CFG policies use 0.1 (BESO) to 0.25-0.3 (Decision Diffuser, a SAIL-style DP port); 0.2
  keeps the unconditional model (needed for w != 1 and for the first request of an episode,
  which has no A^c) well trained while 80 % of the samples learn to follow the condition.
- ``lambda_goal = 0.1``: goals are normalized to [-1, 1] like the actions, so L_goal has the same
  scale as the epsilon MSE at the start of training; 0.1 keeps goal regression a secondary
  objective on the shared trunk so it does not slow the denoiser (the main task) down.
- ``lambda_aux = 1.0`` (only for a network with an auxiliary head, ``aux_dim > 0``): the head
  predicts the normalized task positions from each observation step's features, an MSE on the
  same [-1, 1] scale as the epsilon loss. An image policy's encoders otherwise learn where the
  objects are from the denoising loss alone, a weak, indirect signal (reports/training.md).
- ``P_delta`` = uniform on {0, ..., delta_max}, delta_max = 4: the paper's shift study covers
  0-4 steps, and with T_a = 8, T_f = 4 larger delays leave little of the previous chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .diffusion import DDPMSchedule
from .model import PolicyNet

__all__ = ["VARIANTS", "VariantSpec", "TrainSpec", "make_condition", "compute_loss", "get_variant"]


@dataclass(frozen=True)
class VariantSpec:
    name: str
    uses_condition: bool
    separate_condition: bool
    delay_randomization: bool


VARIANTS: dict[str, VariantSpec] = {
    "dp": VariantSpec("dp", False, False, False),
    "sail": VariantSpec("sail", True, False, False),
    "cfg": VariantSpec("cfg", True, True, False),
    "la_cfg": VariantSpec("la_cfg", True, True, True),
}


def get_variant(name: str) -> VariantSpec:
    if name not in VARIANTS:
        raise ValueError(f"variant must be one of {sorted(VARIANTS)}, got {name!r}")
    return VARIANTS[name]


@dataclass
class TrainSpec:
    """Loss-side hyper-parameters of Algorithm 1 (see module docstring for the choices)."""

    p_drop: float = 0.2
    lambda_goal: float = 0.1
    delta_max: int = 4
    lambda_aux: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_drop <= 1.0:
            raise ValueError(f"p_drop must be in [0, 1], got {self.p_drop}")
        if self.lambda_goal < 0:
            raise ValueError(f"lambda_goal must be >= 0, got {self.lambda_goal}")
        if self.delta_max < 0:
            raise ValueError(f"delta_max must be >= 0, got {self.delta_max}")
        if self.lambda_aux < 0:
            raise ValueError(f"lambda_aux must be >= 0, got {self.lambda_aux}")


def make_condition(
    ac_src: torch.Tensor,
    ac_src_inside: torch.Tensor,
    variant: VariantSpec,
    spec: TrainSpec,
    n_future: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A^c, its validity flag and delta for a batch.

    ``ac_src`` (B, J, D_a) with ac_src[:, j] = a_{t+j}, ``ac_src_inside`` (B, J) bool.
    Returns ac (B, T_f, D_a) (zeros where absent), valid (B,) float 0/1, delta (B,) long.
    """
    B, J, _ = ac_src.shape
    dev = ac_src.device
    dmax = spec.delta_max if variant.delay_randomization else 0
    if J < dmax + n_future:
        raise ValueError(f"ac_src has {J} steps, needs delta_max + T_f = {dmax + n_future}")
    delta = (
        torch.randint(0, dmax + 1, (B,), generator=generator).to(dev)
        if dmax > 0
        else torch.zeros(B, dtype=torch.long, device=dev)
    )
    sel = delta[:, None] + torch.arange(n_future, device=dev)[None]  # (B, T_f)
    ac = torch.gather(ac_src, 1, sel[:, :, None].expand(B, n_future, ac_src.shape[-1]))
    inside = torch.gather(ac_src_inside, 1, sel).all(dim=1)
    keep = torch.rand(B, generator=generator).to(dev) >= spec.p_drop
    valid = (inside & keep).to(ac_src.dtype)
    ac = ac * valid[:, None, None]
    return ac, valid, delta


def compute_loss(
    net: PolicyNet,
    schedule: DDPMSchedule,
    batch: dict[str, torch.Tensor],
    spec: TrainSpec,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = L_DP + lambda_goal * L_goal (Algorithm 1), plus lambda_aux * L_aux for a network with
    an auxiliary head, for one batch of normalized tensors."""
    variant = get_variant(net.cfg.variant)
    x0 = batch["action"]
    B = x0.shape[0]
    dev = x0.device
    images = {c: batch[f"img_{c}"] for c in net.cfg.cameras}
    feat = net.obs_features(batch["obs"], images)
    if variant.uses_condition:
        ac, valid, _ = make_condition(
            batch["ac_src"], batch["ac_src_inside"], variant, spec, net.cfg.n_future_steps, generator
        )
        g = net.encode(feat, ac, valid)
    else:
        g = net.encode(feat)
    n = torch.randint(0, schedule.num_train_steps, (B,), generator=generator).to(dev)
    eps = torch.randn(x0.shape, generator=generator).to(dev)
    eps_pred, goal_pred = net.unet(schedule.add_noise(x0, eps, n), n, g)
    l_dp = F.mse_loss(eps_pred, eps)
    l_goal = F.mse_loss(goal_pred, batch["goal"])
    loss = l_dp + spec.lambda_goal * l_goal
    info = {"l_dp": float(l_dp.detach()), "l_goal": float(l_goal.detach())}
    if net.aux_head is not None:
        if "aux" not in batch:
            raise ValueError("batch: the network has an auxiliary head but the batch has no 'aux' target")
        l_aux = F.mse_loss(net.aux_head(feat), batch["aux"])
        loss = loss + spec.lambda_aux * l_aux
        info["l_aux"] = float(l_aux.detach())
    return loss, {"loss": float(loss.detach()), **info}
