"""Per-chunk inference latency of DP vs LA-CFG (w = 1, batched w != 1, naive two-forward CFG).

All four cases use randomly initialized networks of the same size (``--down-dims``) on the same
machine in the same run. Iterations are interleaved (case order rotated every round) so that a
noisy, shared machine penalizes every case alike; the figure reported is the median.

``lago bench inference --json`` prints one JSON object with the keys ``dp_ms``,
``la_cfg_w1_ms``, ``la_cfg_batched_ms``, ``naive_cfg_ms``, ``ratio_w1``, ``ratio_batched``
(against ``dp_ms``), ``params_m`` (la_cfg network, millions) and ``down_dims``.
"""

from __future__ import annotations

import argparse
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


def _policy(variant: str, down_dims, obs_dim: int, action_dim: int, seed: int, device: str) -> Policy:
    torch.manual_seed(seed)
    net = PolicyNet(ModelConfig(variant=variant, obs_dim=obs_dim, action_dim=action_dim, down_dims=tuple(down_dims)))
    norm = Normalizer.fit(
        {
            "obs": np.stack([-np.ones(obs_dim), np.ones(obs_dim)]),
            "action": np.stack([-np.ones(action_dim), np.ones(action_dim)]),
            "goal": np.stack([-np.ones(3), np.ones(3)]),
        }
    )
    return Policy(net, norm, device=device, model_id=f"bench-{variant}")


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
) -> dict:
    """Median per-chunk latency (ms) of each case; see the module docstring for the keys."""
    if iters < 1 or warmup < 0:
        raise ValueError("iters must be >= 1 and warmup >= 0")
    if threads:
        torch.set_num_threads(int(threads))
    dp = _policy("dp", down_dims, obs_dim, action_dim, seed, device)
    la = _policy("la_cfg", down_dims, obs_dim, action_dim, seed, device)
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (dp.n_obs_steps, obs_dim)).astype(np.float32)
    fut = rng.uniform(-1, 1, (la.n_future_steps, action_dim)).astype(np.float32)
    cases = {
        "dp_ms": lambda s: dp.predict(obs, None, seed=s),
        "la_cfg_w1_ms": lambda s: la.predict(obs, fut, w=1.0, seed=s),
        "la_cfg_batched_ms": lambda s: la.predict(obs, fut, w=w, seed=s, mode="batched"),
        "naive_cfg_ms": lambda s: la.predict(obs, fut, w=w, seed=s, mode="naive"),
    }
    names = list(cases)
    times: dict[str, list[float]] = {n: [] for n in names}
    sync = torch.cuda.synchronize if la.device.type == "cuda" else (lambda: None)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=warmup + iters, desc="bench inference", file=sys.stderr)
    for r in range(warmup + iters):
        order = names[r % len(names):] + names[: r % len(names)]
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
    out["down_dims"] = list(down_dims)
    out["iters"] = iters
    out["threads"] = torch.get_num_threads()
    out["device"] = str(la.device)
    out["w"] = w
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago bench inference",
        description="Per-chunk latency (8-step DDIM) of dp vs la_cfg (w=1, batched CFG, naive CFG).",
    )
    p.add_argument("--down-dims", default="64,128,256", help="U-Net widths, e.g. 64,128,256")
    p.add_argument("--iters", type=int, default=30, help="timed iterations per case (after warmup)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--w", type=float, default=1.5, help="guidance scale for the CFG cases")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    a = p.parse_args(argv)
    try:
        dims = tuple(int(x) for x in a.down_dims.split(",") if x.strip())
        res = run(dims, a.iters, a.warmup, a.threads, w=a.w, device=a.device, progress=not a.json)
    except ValueError as e:
        print(f"lago bench inference: error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>18}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
