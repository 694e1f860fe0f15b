"""Per-chunk inference latency of DP vs LA-CFG (w = 1, batched w != 1, naive two-forward CFG).

All four cases use randomly initialized networks of the deployed policy's architecture (the model
config of the stack file's ``services.inference.params.checkpoint``, resolved as the inference
service resolves it; ``--down-dims`` overrides the widths) with the service's torch threads,
device and DDIM step count, on the same machine in the same run. ``deployed_case`` names the
case the service runs (``la_cfg_w1_ms`` at the stack's guidance 1, else the batched CFG one, at
the stack's guidance). ``--config`` and ``--param inference.KEY=VALUE`` select another stack. Iterations are interleaved (case order rotated every round) so that a
noisy, shared machine penalizes every case alike; the figure reported is the median.

``lago bench inference --json`` prints one JSON object with the keys ``dp_ms``,
``la_cfg_w1_ms``, ``la_cfg_batched_ms``, ``naive_cfg_ms``, ``ratio_w1``, ``ratio_batched``
(against ``dp_ms``), ``params_m`` (la_cfg network, millions), ``down_dims``, ``deployed_case`` and
``config`` (the parameters used).

``--cameras ext0,wrist`` adds the same la_cfg policy with an image encoder per camera (DP's
ResNet-18 trunk with GroupNorm and spatial softmax, ``--image-widths``, T_o frames of
``--image-size`` pixels, center-cropped as in evaluation), interleaved with the cases above:
``image_encode_ms`` (the encoders and the low-dim features: once per request, not per DDIM
step), ``image_la_cfg_w1_ms`` (a whole chunk), ``image_ratio_w1`` (against ``la_cfg_w1_ms``) and
``image_params_m``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import numpy as np
import torch

from services.inference.dataset import Normalizer
from services.inference.model import ModelConfig, PolicyNet, count_params
from services.inference.policy import Policy

__all__ = ["run", "main"]


def deployed_params(cfg=None):
    """(InferenceParams, the checkpoint's ModelConfig, its DDIM step count) of the stack config
    ``cfg`` (default: the one the service loads), resolved as the inference service resolves them."""
    from common.config import load_config
    from lago.bench.deployed import service_params
    from services.inference.policy import resolve_checkpoint
    from services.inference.server import InferenceParams, checkpoint_path

    cfg = cfg if cfg is not None else load_config()
    p = service_params(cfg, "inference", InferenceParams)
    ck = checkpoint_path(p)
    if not ck.exists():
        raise FileNotFoundError(f"checkpoint {ck} does not exist (services.inference.params.checkpoint)")
    meta = json.loads((resolve_checkpoint(ck) / "config.json").read_text())
    steps = p.num_steps or int(meta.get("num_inference_steps", 8))
    return p.model_copy(update={"checkpoint": str(ck)}), ModelConfig.from_json(meta["model"]), steps


def _policy(
    variant: str,
    down_dims,
    obs_dim: int,
    action_dim: int,
    seed: int,
    device: str,
    model: ModelConfig | None = None,
    num_steps: int = 8,
) -> Policy:
    torch.manual_seed(seed)
    if model is not None:
        mc = dataclasses.replace(model, variant=variant, down_dims=tuple(down_dims))
    else:
        mc = ModelConfig(variant=variant, obs_dim=obs_dim, action_dim=action_dim, down_dims=tuple(down_dims))
    net = PolicyNet(mc)
    norm = Normalizer.fit(
        {
            "obs": np.stack([-np.ones(obs_dim), np.ones(obs_dim)]),
            "action": np.stack([-np.ones(action_dim), np.ones(action_dim)]),
            "goal": np.stack([-np.ones(3), np.ones(3)]),
        }
    )
    return Policy(net, norm, num_inference_steps=num_steps, device=device, model_id=f"bench-{variant}")


def run(
    down_dims=(64, 128, 256),
    iters: int = 30,
    warmup: int = 5,
    threads: int | None = 1,
    obs_dim: int = 20,
    action_dim: int = 10,
    w: float = 1.5,
    device: str = "cpu",
    seed: int = 0,
    progress: bool = False,
    model: ModelConfig | None = None,
    num_steps: int = 8,
    cameras: tuple[str, ...] = (),
    image_size: int = 96,
    image_widths: tuple[int, ...] = ModelConfig.image_widths,
) -> dict:
    """Median per-chunk latency (ms) of each case; see the module docstring for the keys.

    ``model``: the architecture (obs/action dims...) to build, with ``down_dims``; None: a
    low-dim network of ``obs_dim``/``action_dim``. ``num_steps``: DDIM steps per chunk.
    ``cameras``: add the image cases (module docstring)."""
    if model is not None:
        obs_dim, action_dim = model.obs_dim, model.action_dim
        if model.cameras:
            model = dataclasses.replace(model, cameras=())  # the low-dim cases; images via ``cameras``
    if iters < 1 or warmup < 0:
        raise ValueError("iters must be >= 1 and warmup >= 0")
    if threads:
        torch.set_num_threads(int(threads))
    dp = _policy("dp", down_dims, obs_dim, action_dim, seed, device, model, num_steps)
    la = _policy("la_cfg", down_dims, obs_dim, action_dim, seed, device, model, num_steps)
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (dp.n_obs_steps, obs_dim)).astype(np.float32)
    fut = rng.uniform(-1, 1, (la.n_future_steps, action_dim)).astype(np.float32)
    cases = {
        "dp_ms": lambda s: dp.predict(obs, None, seed=s),
        "la_cfg_w1_ms": lambda s: la.predict(obs, fut, w=1.0, seed=s),
        "la_cfg_batched_ms": lambda s: la.predict(obs, fut, w=w, seed=s, mode="batched"),
        "naive_cfg_ms": lambda s: la.predict(obs, fut, w=w, seed=s, mode="naive"),
    }
    img = None
    if cameras:
        side = int(image_size)
        crop = max(8, round(side * 84 / 96))  # DP's 84 of 96
        base = model or ModelConfig(variant="la_cfg", obs_dim=obs_dim, action_dim=action_dim)
        img_model = dataclasses.replace(
            base,
            cameras=tuple(cameras),
            image_size=(side, side),
            crop_size=(crop, crop),
            image_widths=tuple(image_widths),
        )
        img = _policy("la_cfg", down_dims, obs_dim, action_dim, seed, device, img_model, num_steps)
        img.net.eval()
        frames = {c: rng.integers(0, 256, (img.n_obs_steps, side, side, 3), dtype=np.uint8) for c in cameras}
        frames_t = {c: torch.from_numpy(v)[None].to(img.device) for c, v in frames.items()}
        obs_t = torch.from_numpy(obs)[None].to(img.device)

        def encode_only(_s):
            with torch.inference_mode():
                img.net.obs_features(obs_t, frames_t)

        cases["image_encode_ms"] = encode_only
        cases["image_la_cfg_w1_ms"] = lambda s: img.predict(obs, fut, w=1.0, seed=s, images=frames)
    names = list(cases)
    times: dict[str, list[float]] = {n: [] for n in names}
    sync = torch.cuda.synchronize if la.device.type == "cuda" else (lambda: None)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=warmup + iters, desc="bench inference", file=sys.stderr)
    for r in range(warmup + iters):
        order = names[r % len(names) :] + names[: r % len(names)]
        for n in order:
            sync()
            t0 = time.perf_counter()
            cases[n](r)
            sync()
            dt = (time.perf_counter() - t0) * 1e3
            if r >= warmup:
                times[n].append(dt)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    out = {n: round(statistics.median(v), 3) for n, v in times.items()}
    out["ratio_w1"] = round(out["la_cfg_w1_ms"] / out["dp_ms"], 3)
    out["ratio_batched"] = round(out["la_cfg_batched_ms"] / out["dp_ms"], 3)
    out["params_m"] = round(count_params(la.net) / 1e6, 3)
    if img is not None:
        out["image_ratio_w1"] = round(out["image_la_cfg_w1_ms"] / out["la_cfg_w1_ms"], 3)
        out["image_params_m"] = round(count_params(img.net) / 1e6, 3)
        out["cameras"] = list(cameras)
        out["image_size"] = int(image_size)
        out["image_widths"] = list(image_widths)
    out["down_dims"] = list(down_dims)
    out["iters"] = iters
    out["threads"] = torch.get_num_threads()
    out["device"] = str(la.device)
    out["w"] = w
    out["num_steps"] = num_steps
    return out


def main(argv: list[str] | None = None) -> int:
    from lago.bench.deployed import add_config_args, config_source, describe, stack_from_args

    p = argparse.ArgumentParser(
        prog="lago bench inference",
        description="Per-chunk latency (DDIM) of dp vs la_cfg (w=1, batched CFG, naive CFG) at the deployed "
        "policy's size, threads and device.",
    )
    p.add_argument(
        "--down-dims", default=None, help="U-Net widths, e.g. 64,128,256 (default: the deployed checkpoint's)"
    )
    p.add_argument("--iters", type=int, default=30, help="timed iterations per case (after warmup)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: the stack's inference threads)"
    )
    p.add_argument(
        "--w",
        type=float,
        default=None,
        help="guidance scale of the CFG cases (default: the stack's guidance, or 1.5 where that is 1)",
    )
    p.add_argument("--device", default=None, help="default: the stack's inference device (auto: CUDA when present)")
    p.add_argument("--cameras", default="", help="also time an image policy with these cameras, e.g. ext0,wrist")
    p.add_argument("--image-size", type=int, default=96, help="image side in pixels with --cameras (default 96)")
    p.add_argument(
        "--image-widths",
        default=",".join(map(str, ModelConfig.image_widths)),
        help="image encoder stage widths with --cameras (default DP's ResNet-18: %(default)s)",
    )
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    add_config_args(p, "inference")
    a = p.parse_args(argv)
    try:
        ip, model, steps = deployed_params(stack_from_args(a))
        dims = tuple(int(x) for x in a.down_dims.split(",") if x.strip()) if a.down_dims else tuple(model.down_dims)
        w = a.w if a.w is not None else (ip.guidance if ip.guidance != 1.0 else 1.5)
        threads = a.threads if a.threads is not None else ip.threads
        device = a.device or ip.device
        cams = tuple(c for c in a.cameras.split(",") if c)
        widths = tuple(int(x) for x in a.image_widths.split(",") if x.strip())
        res = run(
            dims,
            a.iters,
            a.warmup,
            threads,
            w=w,
            device=device,
            progress=not a.json,
            model=model,
            num_steps=steps,
            cameras=cams,
            image_size=a.image_size,
            image_widths=widths,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"lago bench inference: error: {e}", file=sys.stderr)
        return 2
    res["deployed_case"] = "la_cfg_w1_ms" if ip.guidance == 1.0 else ("la_cfg_batched_ms" if w == ip.guidance else None)
    res["config"] = {
        "stack": config_source(a),
        "inference": describe(ip),
        "obs_dim": model.obs_dim,
        "action_dim": model.action_dim,
        "checkpoint_down_dims": list(model.down_dims),
    }
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>18}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
