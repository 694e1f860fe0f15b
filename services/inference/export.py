"""``lago export``: a trained checkpoint copied to where it ships (``checkpoints/<name>``).

A training checkpoint holds the EMA weights (``model.safetensors``), the config and the
normalizer; the optimizer state next to them is for resuming only and is left behind. With
``--fp16`` the floating-point weights are stored as float16: half the size (a 4.9 M-parameter
U-Net is 9.9 MB instead of 19.7 MB), and :meth:`Policy.load` casts them back to float32, so
inference runs as before on weights rounded to 11 significant bits (values below float16's
normal range keep an absolute error under 3e-8). A tensor with a value beyond float16's range,
or a non-finite one, stays float32.

Usage: ``lago export RUN_OR_CKPT DEST [--fp16]`` (RUN_OR_CKPT: a checkpoint directory, or a run
directory whose ``latest.json`` names one).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Sequence

import torch
from safetensors.torch import load_file, save_file

from services.inference.policy import resolve_checkpoint

__all__ = ["export_checkpoint", "main"]

_FP16_MAX = float(torch.finfo(torch.float16).max)


def _half(t: torch.Tensor) -> torch.Tensor:
    """``t`` as float16 when it fits (finite and within float16's range), else unchanged."""
    if not t.is_floating_point() or t.dtype == torch.float16 or t.numel() == 0:
        return t
    a = t.detach().abs()
    if not torch.isfinite(a).all() or a.max().item() > _FP16_MAX:
        return t
    return t.to(torch.float16)


def export_checkpoint(src: str | Path, dest: str | Path, fp16: bool = False) -> dict:
    """Copy the checkpoint at ``src`` (or its run's latest) to ``dest``; returns a summary
    ``{"source", "dest", "bytes", "fp16_tensors", "fp32_tensors"}``. ``dest`` is replaced."""
    ck = resolve_checkpoint(src)
    dest = Path(dest)
    if dest.resolve() == ck.resolve():
        raise ValueError(f"dest: the same directory as the checkpoint ({ck})")
    tensors = load_file(str(ck / "model.safetensors"))
    if fp16:
        tensors = {k: _half(v) for k, v in tensors.items()}
    n16 = sum(v.dtype == torch.float16 for v in tensors.values())
    cfg = json.loads((ck / "config.json").read_text())
    cfg["weights_dtype"] = "float16" if fp16 else "float32"
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_file(
        {k: v.contiguous() for k, v in tensors.items()},
        str(tmp / "model.safetensors"),
        metadata={"format": str(cfg.get("format", "")), "weights_dtype": cfg["weights_dtype"]},
    )
    (tmp / "config.json").write_text(json.dumps(cfg, indent=1))
    shutil.copy2(ck / "normalizer.json", tmp / "normalizer.json")
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)
    return {
        "source": str(ck),
        "dest": str(dest),
        "bytes": sum(f.stat().st_size for f in dest.iterdir()),
        "fp16_tensors": int(n16),
        "fp32_tensors": int(len(tensors) - n16),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago export",
        description="Copy a trained checkpoint (EMA weights, config, normalizer) to where it ships, "
        "optionally with float16 weights (half the size; loaded as float32).",
    )
    p.add_argument("source", help="a checkpoint directory, or a run directory (its latest.json)")
    p.add_argument("dest", help="the directory to write, e.g. checkpoints/pick_place_la_cfg (replaced)")
    p.add_argument("--fp16", action="store_true", help="store the floating-point weights as float16")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    a = p.parse_args(argv)
    try:
        r = export_checkpoint(a.source, a.dest, a.fp16)
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago export: {exc}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(r))
    else:
        print(
            f"{r['source']} -> {r['dest']}: {r['bytes'] / 1e6:.1f} MB "
            f"({r['fp16_tensors']} float16 tensors, {r['fp32_tensors']} float32)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
