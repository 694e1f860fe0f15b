"""Networks of the LAGO policy: Diffusion Policy's ConditionalUnet1D, observation encoders,
the future-action condition embedding and the goal head.

Layout follows Diffusion Policy (Chi et al.): Conv1d blocks with kernel 5, GroupNorm(8), Mish;
FiLM (scale and bias) from a conditioning vector = [diffusion-step embedding, global condition];
three encoder levels, two mid blocks at horizon/4, two decoder levels with skips.

Two additions for LAGO:
- the goal head: global average pooling over the horizon of the mid-block (bottleneck)
  output followed by an MLP to a 3-D goal (paper §III-C);
- FiLM is split into a step part and a global part. DP's FiLM is ``Linear(Mish([s, g]))``;
  since Mish is elementwise that equals ``W_s Mish(s) + W_g Mish(g) + b``. The global part is
  constant over the DDIM steps of one chunk, so sampling computes it once per chunk
  (:meth:`ConditionalUnet1D.prepare_global`) instead of at every denoising step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from common.config import DEFAULT_TIMING

from .dataset import ACTION_FRAMES, OBS_FEATURES

__all__ = [
    "ModelConfig",
    "SinusoidalPosEmb",
    "ConditionalUnet1D",
    "LowDimEncoder",
    "ImageEncoder",
    "SpatialSoftmax",
    "PolicyNet",
    "count_params",
]

VARIANT_NAMES = ("dp", "sail", "cfg", "la_cfg")


@dataclass
class ModelConfig:
    """Everything needed to rebuild a :class:`PolicyNet` (saved as JSON with checkpoints)."""

    variant: str = "la_cfg"
    obs_dim: int = 20
    action_dim: int = 10
    goal_dim: int = 3
    horizon: int = DEFAULT_TIMING.T_p
    n_obs_steps: int = DEFAULT_TIMING.T_o
    n_future_steps: int = DEFAULT_TIMING.T_f
    down_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    # Low-dim encoder: None = identity (DP's low-dim policy), else hidden width of a 2-layer MLP.
    lowdim_hidden: int | None = None
    lowdim_out: int | None = None
    # Future-action condition embedding width (cfg / la_cfg).
    cond_embed_dim: int = 64
    goal_hidden: int = 256
    # Image encoders, one per camera (empty = low-dim only).
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (96, 96)
    crop_size: tuple[int, int] | None = (84, 84)
    image_widths: tuple[int, ...] = (64, 128, 256, 512)
    image_keypoints: int = 32
    image_feature_dim: int = 64
    # Observation features (services.inference.dataset.derive_obs): "relative" appends task
    # positions relative to the hand, "pairwise" also target - object, "near" those differences
    # again squashed at 1 cm for contact precision, "proprio" keeps the robot's
    # own state only (image policies); obs_dim is then the derived width and obs_keys the layout
    # of the observation the robot sends.
    obs_features: str = "absolute"
    obs_keys: tuple = ()
    # Action positions in world coordinates, or relative to the newest observation's hand ("ee":
    # services.inference.dataset.to_action_frame); a checkpoint without the key is "world".
    action_frame: str = "world"
    # Auxiliary head (training only): a linear map from each step's features to the task
    # positions the observation no longer holds (ReplayDataset's aux_state). 0 = none.
    aux_dim: int = 0

    def __post_init__(self) -> None:
        if self.variant not in VARIANT_NAMES:
            raise ValueError(f"variant must be one of {VARIANT_NAMES}, got {self.variant!r}")
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(self.image_size)
        self.crop_size = None if self.crop_size is None else tuple(self.crop_size)
        self.image_widths = tuple(self.image_widths)
        self.obs_keys = tuple((str(k), int(n)) for k, n in self.obs_keys)
        if self.obs_features not in OBS_FEATURES:
            raise ValueError(f"obs_features must be one of {OBS_FEATURES}, got {self.obs_features!r}")
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if self.obs_features != "absolute" and not self.obs_keys:
            raise ValueError(f"obs_features {self.obs_features!r} needs obs_keys")
        if len(self.down_dims) < 1:
            raise ValueError("down_dims must not be empty")
        if self.aux_dim < 0:
            raise ValueError(f"aux_dim must be >= 0, got {self.aux_dim}")
        if self.horizon % (2 ** (len(self.down_dims) - 1)) != 0:
            raise ValueError(f"horizon {self.horizon} must be divisible by 2**(len(down_dims)-1)")
        for d in self.down_dims:
            if d % self.n_groups != 0:
                raise ValueError(f"down_dims entries must be divisible by n_groups={self.n_groups}")

    @property
    def uses_condition(self) -> bool:
        return self.variant != "dp"

    @property
    def input_obs_dim(self) -> int:
        """Width of the observation the robot sends (before derive_obs); for ``proprio``, the
        robot-state prefix, which is all such a policy reads (a wider observation is cut to it)."""
        if self.obs_features == "proprio":
            return self.obs_dim
        return sum(n for _, n in self.obs_keys) if self.obs_features != "absolute" else self.obs_dim

    def to_json(self) -> dict:
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
        d["obs_keys"] = [[k, n] for k, n in self.obs_keys]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "ModelConfig":
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


# --------------------------------------------------------------------------- U-Net pieces


class SinusoidalPosEmb(nn.Module):
    """Half sin, half cos of the integer diffusion step (as in DDPM / DP)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 != 0 or dim < 4:
            raise ValueError("step embedding dim must be even and >= 4")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class GemmConv1d(nn.Conv1d):
    """Same-padded stride-1 Conv1d; on CPU computed as one im2col GEMM over the whole batch.

    PyTorch's CPU conv for these small (C, T) shapes runs per sample, reading the weights once
    per sample, so a batch of 2 (the CFG pair) costs about twice a batch of 1. One GEMM over
    B*T columns reads them once, which is what makes batched CFG cheap here; a training step
    (forward and backward) is also about a fifth faster at batch 64 and 256 (BENCHMARKS.md,
    training). Same weights, result and gradients as nn.Conv1d (checked in the tests); CUDA
    uses the native kernel.
    """

    #: False: the native kernel on CPU too (``lago bench training`` compares the two)
    cpu_gemm = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, T = x.shape
        if x.is_cuda or not self.cpu_gemm or self.stride != (1,) or self.dilation != (1,) or self.groups != 1:
            return super().forward(x)
        k = self.kernel_size[0]
        p = self.padding[0]
        cols = F.pad(x, (p, p)).unfold(2, k, 1)  # (B, C, T, k)
        cols = cols.permute(0, 2, 1, 3).reshape(B * T, C * k)
        y = F.linear(cols, self.weight.reshape(self.out_channels, C * k), self.bias)
        return y.reshape(B, T, self.out_channels).transpose(1, 2)


class Conv1dBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, k: int, n_groups: int):
        super().__init__()
        self.conv = GemmConv1d(c_in, c_out, k, padding=k // 2)
        self.norm = nn.GroupNorm(n_groups, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(self.norm(self.conv(x)))


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM (per-channel scale and bias) between them."""

    def __init__(self, c_in: int, c_out: int, step_dim: int, global_dim: int, k: int, n_groups: int):
        super().__init__()
        self.block0 = Conv1dBlock(c_in, c_out, k, n_groups)
        self.block1 = Conv1dBlock(c_out, c_out, k, n_groups)
        self.c_out = c_out
        # FiLM(Linear(Mish([s, g]))) split into its step and global parts (see module doc).
        self.film_step = nn.Linear(step_dim, 2 * c_out)
        self.film_global = nn.Linear(global_dim, 2 * c_out, bias=False) if global_dim > 0 else None
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def global_part(self, g_mish: torch.Tensor) -> torch.Tensor | None:
        return None if self.film_global is None else self.film_global(g_mish)

    def forward(self, x: torch.Tensor, s_mish: torch.Tensor, g_part: torch.Tensor | None) -> torch.Tensor:
        h = self.block0(x)
        film = self.film_step(s_mish)
        if g_part is not None:
            film = film + g_part
        scale, bias = film[:, : self.c_out, None], film[:, self.c_out :, None]
        h = scale * h + bias
        h = self.block1(h)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """DP's ConditionalUnet1D with FiLM from the step embedding and a global condition,
    plus the LAGO goal head on the mid-block output.

    ``forward(sample (B, T, D_a), timestep (B,) or int, global_cond (B, G)) -> (eps, goal)``.
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (64, 128, 256),
        step_embed_dim: int = 128,
        kernel_size: int = 5,
        n_groups: int = 8,
        goal_dim: int = 3,
        goal_hidden: int = 256,
    ):
        super().__init__()
        dims = [input_dim, *down_dims]
        self.global_cond_dim = global_cond_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, step_embed_dim * 4),
            nn.Mish(),
            nn.Linear(step_embed_dim * 4, step_embed_dim),
        )
        sd, gd, k, ng = step_embed_dim, global_cond_dim, kernel_size, n_groups
        self.down = nn.ModuleList()
        n_levels = len(down_dims)
        for i, (ci, co) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == n_levels - 1
            self.down.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(ci, co, sd, gd, k, ng),
                        ConditionalResidualBlock1D(co, co, sd, gd, k, ng),
                        nn.Conv1d(co, co, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, sd, gd, k, ng), ConditionalResidualBlock1D(mid, mid, sd, gd, k, ng)]
        )
        self.up = nn.ModuleList()
        rev = list(reversed(down_dims))
        for ci, co in zip(rev[:-1], rev[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(2 * ci, co, sd, gd, k, ng),
                        ConditionalResidualBlock1D(co, co, sd, gd, k, ng),
                        nn.ConvTranspose1d(co, co, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], k, ng), nn.Conv1d(down_dims[0], input_dim, 1)
        )
        self.goal_head = nn.Sequential(
            nn.Linear(mid, goal_hidden),
            nn.Mish(),
            nn.Linear(goal_hidden, goal_hidden),
            nn.Mish(),
            nn.Linear(goal_hidden, goal_dim),
        )

    def _blocks(self) -> list[ConditionalResidualBlock1D]:
        out: list[ConditionalResidualBlock1D] = []
        for lvl in self.down:
            out += [lvl[0], lvl[1]]
        out += [self.mid[0], self.mid[1]]
        for lvl in self.up:
            out += [lvl[0], lvl[1]]
        return out

    def prepare_global(self, global_cond: torch.Tensor | None) -> list[torch.Tensor | None]:
        """Global FiLM parts of every residual block; constant over a chunk's DDIM steps."""
        blocks = self._blocks()
        if global_cond is None or self.global_cond_dim == 0:
            return [None] * len(blocks)
        if global_cond.shape[-1] != self.global_cond_dim:
            raise ValueError(f"global_cond has {global_cond.shape[-1]} features, expected {self.global_cond_dim}")
        g = F.mish(global_cond)
        return [b.global_part(g) for b in blocks]

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | int,
        global_cond: torch.Tensor | None = None,
        prepared: list[torch.Tensor | None] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B = sample.shape[0]
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], device=sample.device)
        timestep = timestep.reshape(-1).to(sample.device)
        if timestep.numel() == 1 and B > 1:
            timestep = timestep.expand(B)
        if prepared is None:
            prepared = self.prepare_global(global_cond)
        s = F.mish(self.step_encoder(timestep))
        it = iter(prepared)
        x = sample.transpose(1, 2)  # (B, D_a, T)
        skips = []
        for b0, b1, down in self.down:
            x = b0(x, s, next(it))
            x = b1(x, s, next(it))
            skips.append(x)
            x = down(x)
        x = self.mid[0](x, s, next(it))
        x = self.mid[1](x, s, next(it))
        goal = self.goal_head(x.mean(dim=-1))  # GAP over the horizon of the bottleneck
        for b0, b1, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = b0(x, s, next(it))
            x = b1(x, s, next(it))
            x = up(x)
        x = self.final(x)
        return x.transpose(1, 2), goal


# --------------------------------------------------------------------------- observation encoders


class LowDimEncoder(nn.Module):
    """Identity (DP's low-dim policy) or a small 2-layer MLP on the normalized low-dim obs."""

    def __init__(self, obs_dim: int, hidden: int | None = None, out: int | None = None):
        super().__init__()
        if hidden is None:
            self.net = nn.Identity()
            self.out_dim = obs_dim
        else:
            o = out or hidden
            self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Mish(), nn.Linear(hidden, o))
            self.out_dim = o

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SpatialSoftmax(nn.Module):
    """Keypoints as the expected (x, y) under a per-channel softmax over the feature map."""

    def __init__(self, c_in: int, num_kp: int):
        super().__init__()
        self.kp = nn.Conv2d(c_in, num_kp, 1)
        self.num_kp = num_kp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.kp(x)
        B, K, H, W = x.shape
        ys = torch.linspace(-1.0, 1.0, H, device=x.device)
        xs = torch.linspace(-1.0, 1.0, W, device=x.device)
        attn = torch.softmax(x.reshape(B, K, H * W), dim=-1).reshape(B, K, H, W)
        ex = (attn.sum(dim=2) * xs).sum(-1)
        ey = (attn.sum(dim=3) * ys).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(B, 2 * K)


def _gn(c: int) -> nn.GroupNorm:
    # DP replaces BatchNorm with GroupNorm(C/16) so EMA works; keep >= 1 group for tiny widths.
    return nn.GroupNorm(max(1, c // 16), c)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.c1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.n1 = _gn(c_out)
        self.c2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.n2 = _gn(c_out)
        self.short = (
            nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))
            if (stride != 1 or c_in != c_out)
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.n1(self.c1(x)))
        h = self.n2(self.c2(h))
        return F.relu(h + self.short(x))


class ImageEncoder(nn.Module):
    """ResNet-18-style trunk (GroupNorm, from scratch) -> spatial softmax -> Linear -> feature.

    Input: uint8 images (N, H, W, 3). Random crop in training, center crop in eval (as DP).
    """

    def __init__(
        self,
        widths: Sequence[int] = (64, 128, 256, 512),
        num_kp: int = 32,
        feature_dim: int = 64,
        crop_size: tuple[int, int] | None = (84, 84),
    ):
        super().__init__()
        w0 = widths[0]
        self.stem = nn.Sequential(nn.Conv2d(3, w0, 7, 2, 3, bias=False), _gn(w0), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        layers = []
        c = w0
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            layers += [BasicBlock(c, w, stride), BasicBlock(w, w, 1)]
            c = w
        self.layers = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(c, num_kp)
        self.fc = nn.Linear(2 * num_kp, feature_dim)
        self.crop_size = crop_size
        self.out_dim = feature_dim

    def _crop(self, x: torch.Tensor) -> torch.Tensor:
        if self.crop_size is None:
            return x
        ch, cw = self.crop_size
        H, W = x.shape[-2:]
        if ch > H or cw > W:
            raise ValueError(f"crop {self.crop_size} larger than image {(H, W)}")
        if self.training:
            i = int(torch.randint(0, H - ch + 1, (1,)))
            j = int(torch.randint(0, W - cw + 1, (1,)))
        else:
            i, j = (H - ch) // 2, (W - cw) // 2
        return x[..., i : i + ch, j : j + cw]

    def forward(self, img_u8: torch.Tensor) -> torch.Tensor:
        x = img_u8.permute(0, 3, 1, 2).float() * (2.0 / 255.0) - 1.0
        x = self._crop(x)
        return self.fc(self.pool(self.layers(self.stem(x))))


# --------------------------------------------------------------------------- full policy network


class PolicyNet(nn.Module):
    """Observation encoders + future-action condition + U-Net, per variant.

    Conditioning per variant (A^c is T_f x D_a normalized actions, ``valid`` its 0/1 flag):
    - ``dp``:    global = flatten_over_T_o(c_k), c_k = [z_k, x_k]
    - ``sail``:  global = flatten_over_T_o([c_k, flatten(A^c), valid]) (A^c replicated per step)
    - ``cfg``, ``la_cfg``: global = [flatten_over_T_o(c_k), MLP([flatten(A^c), valid])]
    An absent condition is A^c = 0 with valid = 0 (the paper's ∅ ≡ 0, plus the flag).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.lowdim = LowDimEncoder(cfg.obs_dim, cfg.lowdim_hidden, cfg.lowdim_out)
        self.cams = nn.ModuleDict(
            {
                c: ImageEncoder(cfg.image_widths, cfg.image_keypoints, cfg.image_feature_dim, cfg.crop_size)
                for c in cfg.cameras
            }
        )
        per_step = self.lowdim.out_dim + cfg.image_feature_dim * len(cfg.cameras)
        # reads c_k, so its loss shapes the encoders; the policy's sampling never calls it
        self.aux_head = nn.Linear(per_step, cfg.aux_dim) if cfg.aux_dim > 0 else None
        ac_flat = cfg.n_future_steps * cfg.action_dim + 1
        if cfg.variant == "sail":
            per_step += ac_flat
            self.cond_embed = None
            gdim = per_step * cfg.n_obs_steps
        elif cfg.variant in ("cfg", "la_cfg"):
            self.cond_embed = nn.Sequential(
                nn.Linear(ac_flat, cfg.cond_embed_dim), nn.Mish(), nn.Linear(cfg.cond_embed_dim, cfg.cond_embed_dim)
            )
            gdim = per_step * cfg.n_obs_steps + cfg.cond_embed_dim
        else:
            self.cond_embed = None
            gdim = per_step * cfg.n_obs_steps
        self.global_cond_dim = gdim
        self.unet = ConditionalUnet1D(
            cfg.action_dim,
            gdim,
            cfg.down_dims,
            cfg.step_embed_dim,
            cfg.kernel_size,
            cfg.n_groups,
            cfg.goal_dim,
            cfg.goal_hidden,
        )

    def obs_features(self, obs: torch.Tensor, images: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Per-step features c_k: (B, T_o, F) from normalized obs (B, T_o, D_o) and uint8 images."""
        B, To = obs.shape[:2]
        feats = [self.lowdim(obs)]
        for name, enc in self.cams.items():
            if images is None or name not in images:
                raise ValueError(f"images: missing camera {name!r}")
            img = images[name]
            z = enc(img.reshape(B * To, *img.shape[2:]))
            feats.append(z.reshape(B, To, -1))
        return torch.cat(feats, dim=-1)

    def encode(
        self,
        obs_feat: torch.Tensor,
        ac: torch.Tensor | None = None,
        ac_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Global condition (B, G) from per-step obs features and the (normalized) A^c.

        ``ac``: (B, T_f, D_a) or None (absent for all); ``ac_valid``: (B,) 0/1; entries whose
        flag is 0 are zeroed here so an absent condition never leaks its values.
        """
        B = obs_feat.shape[0]
        cfg = self.cfg
        if cfg.variant == "dp":
            return obs_feat.reshape(B, -1)
        if ac is None:
            ac = obs_feat.new_zeros(B, cfg.n_future_steps, cfg.action_dim)
            ac_valid = obs_feat.new_zeros(B)
        elif ac_valid is None:
            ac_valid = obs_feat.new_ones(B)
        v = ac_valid.to(obs_feat.dtype).reshape(B, 1)
        a = torch.cat([ac.reshape(B, -1) * v, v], dim=-1)
        if cfg.variant == "sail":
            a = a[:, None, :].expand(B, obs_feat.shape[1], a.shape[-1])
            return torch.cat([obs_feat, a], dim=-1).reshape(B, -1)
        return torch.cat([obs_feat.reshape(B, -1), self.cond_embed(a)], dim=-1)

    def forward(
        self,
        noisy: torch.Tensor,
        timestep: torch.Tensor,
        obs: torch.Tensor,
        ac: torch.Tensor | None = None,
        ac_valid: torch.Tensor | None = None,
        images: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        g = self.encode(self.obs_features(obs, images), ac, ac_valid)
        return self.unet(noisy, timestep, g)


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def resolve_device(device: "str | torch.device") -> torch.device:
    """``"auto"`` is CUDA when present, else the CPU; anything else as torch names it."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"device: {e}") from None
