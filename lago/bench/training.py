"""Training step time of the diffusion policy on this machine (``lago bench training``).

One case is one full training step as ``lago train`` runs it: the variant's loss (paper
Algorithm 1, :func:`services.inference.variants.compute_loss`), backward, AdamW and the EMA
update, on a synthetic batch of the given widths. Cases: each batch size, with the CPU
convolution as one GEMM (:class:`services.inference.model.GemmConv1d`, the default) and with
PyTorch's native kernel. Steps are interleaved (case order rotated every round) so a noisy,
shared machine penalizes every case alike; the figure reported is the median.

``lago bench training --json`` prints one JSON object: ``cases`` (per case ``ms_per_step``,
``samples_per_s``), ``gemm_speedup`` per batch (native ms / GEMM ms), ``params_m``,
``threads`` and ``config``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

from services.inference.diffusion import DDPMSchedule
from services.inference.model import GemmConv1d, ModelConfig, PolicyNet, count_params
from services.inference.train import EMA, TrainConfig
from services.inference.variants import TrainSpec, compute_loss

__all__ = ["run", "main"]


def _batch(cfg: ModelConfig, B: int, delta_max: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    J = delta_max + cfg.n_future_steps
    return {
        "obs": torch.randn(B, cfg.n_obs_steps, cfg.obs_dim, generator=gen),
        "action": torch.randn(B, cfg.horizon, cfg.action_dim, generator=gen),
        "goal": torch.randn(B, cfg.goal_dim, generator=gen),
        "ac_src": torch.randn(B, J, cfg.action_dim, generator=gen),
        "ac_src_inside": torch.ones(B, J, dtype=torch.bool),
    }


def run(
    batches=(TrainConfig.batch, 256),
    variant: str = TrainConfig.variant,
    down_dims=TrainConfig.down_dims,
    obs_dim: int = ModelConfig.obs_dim,
    iters: int = 10,
    warmup: int = 2,
    threads: int | None = 1,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """Median ms per training step of each case; see the module docstring for the keys."""
    if iters < 1 or warmup < 0 or not batches or min(batches) < 1:
        raise ValueError("iters must be >= 1, warmup >= 0 and every batch size >= 1")
    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    cfg = ModelConfig(variant=variant, obs_dim=obs_dim, down_dims=tuple(down_dims))
    net = PolicyNet(cfg)
    ema = EMA(net)
    opt = torch.optim.AdamW(
        net.parameters(), lr=TrainConfig.lr, betas=TrainConfig.betas, weight_decay=TrainConfig.weight_decay
    )
    schedule, spec = DDPMSchedule(), TrainSpec()
    gen = torch.Generator().manual_seed(seed)
    data = {B: _batch(cfg, B, spec.delta_max, gen) for B in batches}

    def step(B: int, gemm: bool) -> None:
        GemmConv1d.cpu_gemm = gemm
        loss, _ = compute_loss(net, schedule, data[B], spec, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(net)

    names = [(B, conv) for B in batches for conv in ("gemm", "native")]
    times: dict = {n: [] for n in names}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=warmup + iters, desc="bench training", file=sys.stderr)
    net.train()
    try:
        for r in range(warmup + iters):
            order = names[r % len(names) :] + names[: r % len(names)]
            for B, conv in order:
                t0 = time.perf_counter()
                step(B, conv == "gemm")
                if r >= warmup:
                    times[(B, conv)].append(time.perf_counter() - t0)
            if bar is not None:
                bar.update(1)
    finally:
        GemmConv1d.cpu_gemm = True
        if bar is not None:
            bar.close()
    cases = {}
    for (B, conv), v in times.items():
        med = statistics.median(v)
        cases[f"b{B}_{conv}"] = {
            "batch": B,
            "conv": conv,
            "ms_per_step": round(med * 1e3, 1),
            "samples_per_s": round(B / med, 1),
        }
    speedup = {
        str(B): round(cases[f"b{B}_native"]["ms_per_step"] / cases[f"b{B}_gemm"]["ms_per_step"], 3) for B in batches
    }
    return {
        "cases": cases,
        "gemm_speedup": speedup,
        "params_m": round(count_params(net) / 1e6, 3),
        "threads": torch.get_num_threads(),
        "iters": iters,
        "config": {
            "variant": variant,
            "down_dims": list(down_dims),
            "obs_dim": obs_dim,
            "horizon": cfg.horizon,
            "n_obs_steps": cfg.n_obs_steps,
        },
    }


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x.strip())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago bench training",
        description="Training step time (loss, backward, AdamW, EMA) of a policy variant per batch size, with the "
        "CPU convolution as one GEMM and as PyTorch's native kernel, interleaved in one run.",
    )
    p.add_argument("--batches", type=_ints, default=(TrainConfig.batch, 256), help="batch sizes (default 64,256)")
    p.add_argument("--variant", default=TrainConfig.variant, choices=["dp", "sail", "cfg", "la_cfg"])
    p.add_argument("--down-dims", type=_ints, default=TrainConfig.down_dims, help="U-Net widths")
    p.add_argument("--obs-dim", type=int, default=ModelConfig.obs_dim, help="observation width per step")
    p.add_argument("--iters", type=int, default=10, help="timed steps per case (after warmup)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: one core)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    a = p.parse_args(argv)
    try:
        res = run(a.batches, a.variant, a.down_dims, a.obs_dim, a.iters, a.warmup, a.threads, progress=not a.json)
    except ValueError as e:
        print(f"lago bench training: error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(res))
    else:
        for k, c in res["cases"].items():
            print(f"{k:>12}: {c['ms_per_step']:8.1f} ms/step  {c['samples_per_s']:7.1f} samples/s")
        print(f"gemm speedup: {res['gemm_speedup']}  params {res['params_m']} M  threads {res['threads']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
