"""Does an image policy's encoder see where the objects are? A linear probe on its features.

    python scripts/image_probe.py runs/train/pick_img64w3_la_cfg/ckpt_0006000 --data data/pick_place_img64_dart030

Encodes the dataset's frames with the checkpoint's image encoders (eval mode: centre crop), fits
a ridge regression from the features of every camera to each object position the policy does
not read (for pick_place ``cube_pos`` and ``pad_pos``) on the first 75 % of the episodes, and
prints the held-out episodes' error in cm, beside the error of predicting each position's mean
(what a blind encoder would do). A small error says perception works and a failing policy fails
in its control; an error near the mean's says the encoder has not learnt to see the objects.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import torch
    import zarr

    from services.inference.policy import Policy

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True, help="the image dataset the policy was trained on")
    p.add_argument("--frames", type=int, default=3000, help="frames sampled (default 3000)")
    p.add_argument("--ridge", type=float, default=1e-2, help="ridge penalty on standardized features")
    a = p.parse_args(argv)
    pol = Policy.load(a.checkpoint, device="cpu")
    cams = tuple(pol.cfg.cameras)
    if not cams:
        print(f"error: {a.checkpoint} reads no camera", file=sys.stderr)
        return 2
    g = zarr.open_group(a.data, mode="r")
    ends = np.asarray(g["meta/episode_ends"])
    keys = [tuple(k) for k in g.attrs["obs_keys"]]
    obs = np.asarray(g["data/obs"])
    offs = np.cumsum([0] + [n for _, n in keys])
    targets = {k: (offs[i], offs[i] + n) for i, (k, n) in enumerate(keys) if k.endswith("_pos") and k != "ee_pos"}
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(len(obs), size=min(a.frames, len(obs)), replace=False))
    split = ends[int(0.75 * len(ends)) - 1]  # episodes before this step train the probe
    feats = []
    with torch.no_grad():
        for name in cams:
            enc = pol.net.cams[name]
            arr = g[f"data/img_{name}"]
            out = []
            for s in range(0, len(idx), 256):
                im = torch.from_numpy(np.asarray(arr.get_orthogonal_selection((idx[s : s + 256],))))
                out.append(enc(im).numpy())
            feats.append(np.concatenate(out))
    X = np.concatenate(feats, axis=1)
    X = (X - X.mean(0)) / (X.std(0) + 1e-6)
    X = np.hstack([X, np.ones((len(X), 1))])
    tr, te = idx < split, idx >= split
    print(
        f"{a.checkpoint}: {X.shape[1] - 1} features from {', '.join(cams)}; {tr.sum()} frames fit, {te.sum()} held out"
    )
    for k, (i0, i1) in targets.items():
        Y = obs[idx, i0:i1]
        W = np.linalg.solve(X[tr].T @ X[tr] + a.ridge * np.eye(X.shape[1]), X[tr].T @ Y[tr])
        err = np.linalg.norm(X[te] @ W - Y[te], axis=1)
        base = np.linalg.norm(Y[te] - Y[tr].mean(0), axis=1)
        print(
            f"  {k}: held-out error median {100 * np.median(err):.1f} cm, p90 {100 * np.percentile(err, 90):.1f} cm"
            f" (the mean's: median {100 * np.median(base):.1f} cm)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
