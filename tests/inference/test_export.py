"""``lago export``: a shipped checkpoint, optionally with float16 weights, loads and answers as
the source does (within float16's rounding)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from services.inference.export import _half, export_checkpoint, main
from services.inference.policy import Policy

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "pick_place_la_cfg"


@pytest.fixture(scope="module")
def source() -> Path:
    if not (SHIPPED / "config.json").exists():
        pytest.skip("no shipped checkpoint in this checkout")
    return SHIPPED


def test_fp16_export_halves_the_weights_and_predicts_as_the_source(source, tmp_path):
    r = export_checkpoint(source, tmp_path / "half", fp16=True)
    assert r["fp16_tensors"] > 0
    full = (source / "model.safetensors").stat().st_size
    half = (tmp_path / "half" / "model.safetensors").stat().st_size
    assert half < 0.55 * full
    cfg = json.loads((tmp_path / "half" / "config.json").read_text())
    assert cfg["weights_dtype"] == "float16"
    a, b = Policy.load(source, device="cpu"), Policy.load(tmp_path / "half", device="cpu")
    # loaded back as float32, the weights within float16's rounding of the source's
    pa, pb = dict(a.net.named_parameters()), dict(b.net.named_parameters())
    for k, v in pa.items():
        assert pb[k].dtype == torch.float32
        assert torch.allclose(pb[k], v, rtol=1e-3, atol=1e-4), k
    rng = np.random.default_rng(0)
    c = a.cfg
    obs = rng.uniform(-0.2, 0.6, size=(c.n_obs_steps, c.input_obs_dim)).astype(np.float32)
    obs[:, 3:9] = [1, 0, 0, 0, 1, 0]  # a valid rot6d for the hand's orientation
    act_a, goal_a = a.predict(obs, seed=3)
    act_b, goal_b = b.predict(obs, seed=3)
    assert np.max(np.abs(act_a[:, :3] - act_b[:, :3])) < 5e-3  # metres
    assert np.max(np.abs(goal_a - goal_b)) < 5e-3


def test_plain_export_is_an_exact_copy_and_a_run_dir_resolves(source, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "latest.json").write_text(json.dumps({"checkpoint": "ck", "step": 1}))
    (run / "ck").symlink_to(source, target_is_directory=True)
    assert main([str(run), str(tmp_path / "copy")]) == 0
    src, dst = load_file(str(source / "model.safetensors")), load_file(str(tmp_path / "copy" / "model.safetensors"))
    assert src.keys() == dst.keys() and all(torch.equal(src[k], dst[k]) for k in src)
    # replacing an export leaves no temporary directory behind
    assert main([str(source), str(tmp_path / "copy"), "--fp16"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy", "run"]


def test_out_of_range_tensors_stay_float32_and_bad_paths_are_refused(tmp_path, capsys):
    assert _half(torch.tensor([1.0, -2.5])).dtype == torch.float16
    assert _half(torch.tensor([1e5])).dtype == torch.float32  # beyond 65504
    assert abs(_half(torch.tensor([1e-6, 1.0]))[0].item() - 1e-6) < 3e-8  # a subnormal, kept close
    assert _half(torch.tensor([float("nan")])).dtype == torch.float32
    assert _half(torch.tensor([3], dtype=torch.int64)).dtype == torch.int64
    assert main([str(tmp_path / "nothing"), str(tmp_path / "out")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
