"""Training of the LAGO policy variants (``lago train``).

Recipe (Diffusion Policy's): AdamW lr 1e-4, betas (0.95, 0.999), weight decay 1e-6; cosine
learning-rate decay after a linear warmup (500 steps, or a tenth of a short run), stepped per
batch; EMA of the weights with DP's schedule (decay = 1 - (1 + k)^-0.75, capped at 0.9999).
Loss and condition sampling: :mod:`services.inference.variants` (paper Algorithm 1).

Checkpoint layout (no pickle anywhere; a checkpoint can never execute code when loaded):

    <out>/latest.json                 {"checkpoint": "ckpt_0001000", "step": 1000}
    <out>/ckpt_0001000/model.safetensors       EMA weights (what the policy runs)
    <out>/ckpt_0001000/config.json             model config, train config, step, schedule
    <out>/ckpt_0001000/normalizer.json         min-max stats (obs, action, goal)
    <out>/ckpt_0001000/train_state.safetensors live weights, AdamW moments, RNG state
    <out>/ckpt_0001000/train_state.json        AdamW param groups and scalars
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from common.config import DEFAULT_TIMING

from .dataset import ACTION_FRAMES, NORM_MODES, OBS_FEATURES, Normalizer, ReplayDataset
from .diffusion import DDIM_STEPS, DDPMSchedule
from .model import ModelConfig, PolicyNet, count_params, resolve_device
from .variants import TrainSpec, compute_loss, get_variant

__all__ = ["TrainConfig", "EMA", "train", "main", "save_checkpoint", "latest_checkpoint", "resolve_device"]

FORMAT = "lago-policy-v1"


@dataclass
class TrainConfig:
    """One training run. The network's widths and the loss's hyper-parameters default to
    :class:`ModelConfig`'s and :class:`TrainSpec`'s, the windows to the stack's timing."""

    task: str = "pick_place"
    variant: str = "la_cfg"
    data: str = ""
    out: str | None = None  # default: checkpoints/<task>/<variant>
    steps: int = 10_000
    batch: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup: int = 500
    ema_power: float = 0.75
    ema_max: float = 0.9999
    down_dims: tuple[int, ...] = ModelConfig.down_dims
    cameras: tuple[str, ...] = ModelConfig.cameras
    image_widths: tuple[int, ...] = ModelConfig.image_widths
    lowdim_hidden: int | None = ModelConfig.lowdim_hidden
    step_embed_dim: int = ModelConfig.step_embed_dim
    goal_hidden: int = ModelConfig.goal_hidden
    cond_embed_dim: int = ModelConfig.cond_embed_dim
    p_drop: float = TrainSpec.p_drop
    lambda_goal: float = TrainSpec.lambda_goal
    delta_max: int = TrainSpec.delta_max
    n_obs_steps: int = ModelConfig.n_obs_steps
    horizon: int = ModelConfig.horizon
    n_action_steps: int = DEFAULT_TIMING.T_a
    n_future_steps: int = ModelConfig.n_future_steps
    num_train_timesteps: int = DDPMSchedule.num_train_steps
    num_inference_steps: int = DDIM_STEPS
    ckpt_every: int = 1000
    keep_last: int = 3
    log_every: int = 50
    seed: int = 0
    device: str = "auto"
    resume: bool = False
    stop_after: int | None = None  # end this run early at this step (checkpointed); resume later
    progress: bool = True
    # Normalization mode (services.inference.dataset.NORM_MODES); saved with the checkpoint's
    # normalizer, so a checkpoint keeps whatever it was trained with. rot_identity: min-max
    # scaling of near-constant rot6d entries amplified them up to ~900x, and the same regressor
    # did pick_place 9/10 with rot_identity against 4/10 with limits (reports/training.md).
    norm: str = "rot_identity"
    # Observation features (services.inference.dataset.OBS_FEATURES), saved in the model config.
    obs_features: str = "absolute"
    # Action frame (services.inference.dataset.ACTION_FRAMES), saved in the model config: "ee"
    # takes the chunk's positions relative to the newest observation's hand.
    action_frame: str = "world"
    # Train on the first N demonstrations only (None: all); the overfit diagnostic uses it.
    train_episodes: int | None = None
    # Image policies: an auxiliary head learns the task positions (which the input lacks) from
    # each step's features, weight lambda_aux (variants.py). Training only; the policy still
    # reads images and the robot's own state.
    aux_state: bool = False
    lambda_aux: float = TrainSpec.lambda_aux

    def __post_init__(self) -> None:
        get_variant(self.variant)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.cameras = tuple(self.cameras)
        self.image_widths = tuple(self.image_widths)
        self.betas = tuple(self.betas)
        for name in ("steps", "batch", "ckpt_every", "keep_last", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.data:
            raise ValueError("data: a dataset path is required")
        if self.norm not in NORM_MODES:
            raise ValueError(f"norm: expected one of {NORM_MODES}, got {self.norm!r}")
        if self.obs_features not in OBS_FEATURES:
            raise ValueError(f"obs_features: expected one of {OBS_FEATURES}, got {self.obs_features!r}")
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame: expected one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if self.aux_state and not self.cameras:
            raise ValueError("aux_state: the auxiliary head trains image encoders; it needs --cameras")
        if self.obs_features == "proprio" and not self.cameras:
            raise ValueError(
                "obs_features 'proprio' needs cameras (--cameras ext0,wrist): without object poses "
                "or images the policy cannot see where the objects are"
            )
        if self.train_episodes is not None and self.train_episodes < 1:
            raise ValueError(f"train_episodes must be >= 1, got {self.train_episodes}")

    @property
    def out_dir(self) -> Path:
        return Path(self.out) if self.out else Path("checkpoints") / self.task / self.variant

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


class EMA:
    """DP's EMAModel: decay_k = clamp(1 - (1 + k)^-power, 0, max) with k counted from 0."""

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_value: float = 0.9999):
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_value = power, max_value
        self.step = 0

    def decay(self) -> float:
        k = max(0, self.step - 1)
        if k <= 0:
            return 0.0
        return float(min(self.max_value, max(0.0, 1.0 - (1.0 + k) ** -self.power)))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.step += 1
        d = self.decay()
        for pe, p in zip(self.model.parameters(), model.parameters()):
            pe.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)


def _lr_factor(step: int, warmup: int, total: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    prog = (step - warmup) / max(1, total - warmup)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, prog))))


def _tensor_dict(sd: dict) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().cpu() for k, v in sd.items()}


def save_checkpoint(
    out: Path,
    step: int,
    model_cfg: ModelConfig,
    train_cfg: dict,
    normalizer: Normalizer,
    ema_model: torch.nn.Module,
    live_model: torch.nn.Module | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    generator: torch.Generator | None = None,
    ema_step: int = 0,
) -> Path:
    """Write one checkpoint directory (atomically: written under a temp name, then renamed)."""
    out.mkdir(parents=True, exist_ok=True)
    name = f"ckpt_{step:07d}"
    tmp = out / (name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save_file(_tensor_dict(ema_model.state_dict()), str(tmp / "model.safetensors"), metadata={"format": FORMAT})
    cfg = {
        "format": FORMAT,
        "step": step,
        "model": model_cfg.to_json(),
        "train": train_cfg,
        "num_train_timesteps": train_cfg.get("num_train_timesteps", 100),
        "num_inference_steps": train_cfg.get("num_inference_steps", 8),
        "params": count_params(ema_model),
    }
    (tmp / "config.json").write_text(json.dumps(cfg, indent=1))
    normalizer.save(tmp / "normalizer.json")
    if live_model is not None and optimizer is not None:
        tensors = {f"model.{k}": v for k, v in _tensor_dict(live_model.state_dict()).items()}
        osd = optimizer.state_dict()
        scalars: dict = {"param_groups": osd["param_groups"], "state_scalars": {}, "ema_step": ema_step, "step": step}
        for pid, st in osd["state"].items():
            for k, v in st.items():
                if torch.is_tensor(v):
                    tensors[f"opt.{pid}.{k}"] = v.detach().contiguous().cpu()
                else:
                    scalars["state_scalars"][f"{pid}.{k}"] = v
        if generator is not None:
            tensors["rng.generator"] = generator.get_state()
        save_file(tensors, str(tmp / "train_state.safetensors"))
        (tmp / "train_state.json").write_text(json.dumps(scalars, indent=1))
    final = out / name
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    (out / "latest.json").write_text(json.dumps({"checkpoint": name, "step": step}))
    return final


def latest_checkpoint(out: Path) -> Path | None:
    p = Path(out) / "latest.json"
    if not p.exists():
        return None
    d = Path(out) / json.loads(p.read_text())["checkpoint"]
    return d if d.exists() else None


def _load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict, scalars: dict) -> None:
    state: dict = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, pid, k = key.split(".", 2)
            state.setdefault(int(pid), {})[k] = v
    for key, v in scalars.get("state_scalars", {}).items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    optimizer.load_state_dict({"state": state, "param_groups": scalars["param_groups"]})


def _prune(out: Path, keep: int) -> None:
    ck = sorted(p for p in out.glob("ckpt_*") if p.is_dir() and not p.name.endswith(".tmp"))
    for p in ck[:-keep]:
        shutil.rmtree(p, ignore_errors=True)


def build_model_config(
    cfg: TrainConfig,
    obs_dim: int,
    action_dim: int,
    image_hw: tuple[int, int] | None = None,
    obs_keys=(),
    aux_dim: int = 0,
) -> ModelConfig:
    image = {}
    if image_hw is not None:
        # DP crops 84 of 96 px (random in training, centre in eval): keep that ratio
        image = dict(image_size=image_hw, crop_size=(int(round(image_hw[0] * 0.875)), int(round(image_hw[1] * 0.875))))
    return ModelConfig(
        **image,
        variant=cfg.variant,
        obs_dim=obs_dim,
        obs_features=cfg.obs_features,
        obs_keys=tuple(obs_keys) if cfg.obs_features != "absolute" else (),
        action_frame=cfg.action_frame,
        action_dim=action_dim,
        horizon=cfg.horizon,
        n_obs_steps=cfg.n_obs_steps,
        n_future_steps=cfg.n_future_steps,
        down_dims=cfg.down_dims,
        cameras=cfg.cameras,
        image_widths=cfg.image_widths,
        lowdim_hidden=cfg.lowdim_hidden,
        step_embed_dim=cfg.step_embed_dim,
        goal_hidden=cfg.goal_hidden,
        cond_embed_dim=cfg.cond_embed_dim,
        aux_dim=aux_dim,
    )


def train(config: TrainConfig) -> Path:
    """Train per ``config``; returns the path of the final checkpoint directory."""
    cfg = config
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    ds = ReplayDataset(
        cfg.data,
        cfg.n_obs_steps,
        cfg.horizon,
        cfg.n_action_steps,
        cfg.n_future_steps,
        cfg.delta_max,
        cfg.cameras,
        episodes=None if cfg.train_episodes is None else range(cfg.train_episodes),
        obs_features=cfg.obs_features,
        action_frame=cfg.action_frame,
        aux_state=cfg.aux_state,
    )
    task_attr = ds.attrs.get("task")
    if task_attr is not None and str(task_attr) != cfg.task:
        raise ValueError(f"task: dataset {cfg.data} was collected for task {task_attr!r}, not {cfg.task!r}")
    out = cfg.out_dir
    resume_from = latest_checkpoint(out) if cfg.resume else None
    if resume_from is not None:
        saved = json.loads((resume_from / "config.json").read_text())
        model_cfg = ModelConfig.from_json(saved["model"])
        if model_cfg.variant != cfg.variant:
            raise ValueError(f"variant: checkpoint in {out} is {model_cfg.variant!r}, not {cfg.variant!r}")
        if model_cfg.action_frame != cfg.action_frame:
            raise ValueError(
                f"action_frame: checkpoint in {out} was trained with {model_cfg.action_frame!r}, not {cfg.action_frame!r}"
            )
        if (model_cfg.aux_dim > 0) != cfg.aux_state:
            raise ValueError(f"aux_state: checkpoint in {out} was trained with aux_state={model_cfg.aux_dim > 0}")
        normalizer = Normalizer.load(resume_from / "normalizer.json")
    else:
        hw = None
        if cfg.cameras:
            shapes = {tuple(ds.images[c].shape[1:3]) for c in cfg.cameras}
            if len(shapes) != 1:
                raise ValueError(f"cameras: image sizes differ between cameras: {sorted(shapes)}")
            hw = shapes.pop()
        model_cfg = build_model_config(cfg, ds.obs_dim, ds.action_dim, hw, ds.attrs.get("obs_keys", ()), ds.aux_dim)
        normalizer = ds.fit_normalizer(cfg.norm)
    net = PolicyNet(model_cfg).to(device)
    ema = EMA(net, cfg.ema_power, cfg.ema_max)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    step = 0
    if resume_from is not None:
        ts = load_file(str(resume_from / "train_state.safetensors"))
        scal = json.loads((resume_from / "train_state.json").read_text())
        net.load_state_dict({k[6:]: v for k, v in ts.items() if k.startswith("model.")})
        ema.model.load_state_dict(load_file(str(resume_from / "model.safetensors")))
        ema.step = int(scal["ema_step"])
        _load_optimizer(opt, {k: v.to(device) if not k.endswith(".step") else v for k, v in ts.items()}, scal)
        if "rng.generator" in ts:
            gen.set_state(ts["rng.generator"])
        step = int(scal["step"])
    schedule = DDPMSchedule(cfg.num_train_timesteps)
    spec = TrainSpec(cfg.p_drop, cfg.lambda_goal, cfg.delta_max, cfg.lambda_aux)
    warmup = min(cfg.warmup, max(1, cfg.steps // 10))
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.jsonl"
    tcfg = cfg.to_json()
    last_ckpt = resume_from
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=f"train {cfg.variant}", file=sys.stderr, dynamic_ncols=True)
    net.train()
    running = None
    end = cfg.steps if cfg.stop_after is None else min(cfg.steps, cfg.stop_after)
    while step < end:
        for g in opt.param_groups:
            g["lr"] = cfg.lr * _lr_factor(step, warmup, cfg.steps)
        idx = torch.randint(0, len(ds), (cfg.batch,), generator=gen).numpy()
        nb = ds.get_batch(idx, normalizer)
        batch = {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in nb.items() if k != "t"}
        loss, info = compute_loss(net, schedule, batch, spec, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(net)
        step += 1
        running = info["loss"] if running is None else 0.95 * running + 0.05 * info["loss"]
        if bar is not None:
            bar.update(1)
            if step % 10 == 0 or step == cfg.steps:
                extra = {"aux": f"{info['l_aux']:.4f}"} if "l_aux" in info else {}
                bar.set_postfix(loss=f"{running:.4f}", goal=f"{info['l_goal']:.4f}", **extra)
        if step % cfg.log_every == 0 or step == end:
            with log_path.open("a") as f:
                f.write(json.dumps({"step": step, **info, "lr": opt.param_groups[0]["lr"]}) + "\n")
        if step % cfg.ckpt_every == 0 or step == end:
            last_ckpt = save_checkpoint(out, step, model_cfg, tcfg, normalizer, ema.model, net, opt, gen, ema.step)
            _prune(out, cfg.keep_last)
    if bar is not None:
        bar.close()
    if last_ckpt is None:  # resumed at or past the requested steps
        last_ckpt = latest_checkpoint(out)
    return last_ckpt


def _ints(s: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in s.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def _names(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago train",
        description="Train a LAGO policy variant (dp, sail, cfg, la_cfg) on a `lago collect` zarr dataset. "
        "Writes safetensors checkpoints (EMA weights + JSON config + normalizer) under --out. "
        "The defaults below are a generic start (Diffusion Policy's lr 1e-4, batch 64); the best measured per task on a "
        "CPU (batch 256, lr 5e-4, the task's features, frame and steps) are the recipes in "
        "lago/eval/experiments/recipes.py, which `lago study train` trains by.",
    )
    p.add_argument("--task", required=True, help="task name (must match the dataset's `task` attribute)")
    p.add_argument("--variant", required=True, choices=["dp", "sail", "cfg", "la_cfg"])
    p.add_argument("--data", required=True, help="dataset directory (zarr) written by `lago collect`")
    p.add_argument("--steps", type=int, default=TrainConfig.steps, help="gradient steps (default %(default)s)")
    p.add_argument("--batch", type=int, default=TrainConfig.batch, help="batch size (default %(default)s)")
    p.add_argument("--device", default=TrainConfig.device, help="auto (CUDA if present), cpu, cuda, cuda:1, ...")
    p.add_argument("--out", default=None, help="run directory (default checkpoints/<task>/<variant>)")
    p.add_argument("--down-dims", type=_ints, default=TrainConfig.down_dims, help="U-Net widths, e.g. 64,128,256")
    p.add_argument(
        "--cameras",
        type=_names,
        default=TrainConfig.cameras,
        help="cameras to use, e.g. ext0,wrist (default: low-dim only)",
    )
    p.add_argument(
        "--image-widths",
        type=_ints,
        default=TrainConfig.image_widths,
        help="image encoder stage widths with --cameras (default DP's ResNet-18: 64,128,256,512; "
        "32,64,128,256 runs about 5x faster on a CPU, BENCHMARKS.md)",
    )
    p.add_argument("--seed", type=int, default=TrainConfig.seed)
    p.add_argument("--resume", action="store_true", help="continue from <out>/latest.json (optimizer state too)")
    p.add_argument("--lr", type=float, default=TrainConfig.lr, help="peak learning rate (default %(default)s)")
    p.add_argument("--p-drop", type=float, default=TrainConfig.p_drop, help="CFG condition-drop probability")
    p.add_argument("--lambda-goal", type=float, default=TrainConfig.lambda_goal, help="goal-loss weight")
    p.add_argument("--delta-max", type=int, default=TrainConfig.delta_max, help="la_cfg: delta ~ uniform{0..delta_max}")
    p.add_argument("--ckpt-every", type=int, default=TrainConfig.ckpt_every)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument(
        "--norm",
        choices=NORM_MODES,
        default=TrainConfig.norm,
        help="normalization: limits (min-max per dimension) or rot_identity (rot6d left unscaled)",
    )
    p.add_argument(
        "--obs-features",
        choices=OBS_FEATURES,
        default=TrainConfig.obs_features,
        help="absolute (as the robot sends them), relative (task positions minus the hand appended), "
        "pairwise (relative, plus each task position minus each earlier one: target - object), "
        "near (pairwise, plus each of those differences as tanh(d / 1 cm): millimetre resolution at "
        "contact, for insertions) or "
        "proprio (the robot's own pose and gripper only, no object poses: for image policies, with --cameras)",
    )
    p.add_argument(
        "--action-frame",
        choices=ACTION_FRAMES,
        default=TrainConfig.action_frame,
        help="world (absolute positions, as Diffusion Policy's low-dim tasks) or ee (the chunk's positions "
        "relative to the newest observation's hand: the normalized action resolves finer steps)",
    )
    p.add_argument(
        "--train-episodes", type=int, default=None, help="train on the first N demonstrations only (default: all)"
    )
    p.add_argument(
        "--aux-state",
        action="store_true",
        help="image policies: train an auxiliary head to predict the object and target positions from each "
        "step's image and robot-state features (the simulator records them; the policy does not read them)",
    )
    p.add_argument(
        "--lambda-aux", type=float, default=TrainConfig.lambda_aux, help="auxiliary-loss weight (default %(default)s)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object with the result on stdout")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        cfg = TrainConfig(
            task=a.task,
            variant=a.variant,
            data=a.data,
            out=a.out,
            steps=a.steps,
            batch=a.batch,
            lr=a.lr,
            down_dims=a.down_dims,
            cameras=a.cameras,
            image_widths=a.image_widths,
            p_drop=a.p_drop,
            lambda_goal=a.lambda_goal,
            delta_max=a.delta_max,
            ckpt_every=a.ckpt_every,
            seed=a.seed,
            device=a.device,
            resume=a.resume,
            progress=not a.no_progress,
            norm=a.norm,
            train_episodes=a.train_episodes,
            obs_features=a.obs_features,
            action_frame=a.action_frame,
            aux_state=a.aux_state,
            lambda_aux=a.lambda_aux,
        )
        path = train(cfg)
    except ValueError as e:
        print(f"lago train: error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps({"checkpoint": str(path), "variant": cfg.variant, "task": cfg.task}))
    else:
        print(f"checkpoint: {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
