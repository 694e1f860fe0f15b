"""lago bench inference measures the deployed policy's architecture, threads and step count."""

from __future__ import annotations

import json

from common.config import load_config
from lago.bench.inference import deployed_params, main
from services.inference.server import InferenceParams


def test_defaults_come_from_the_stack_file(capsys, monkeypatch):
    monkeypatch.delenv("LAGO_CONFIG", raising=False)
    ip, model, steps = deployed_params(load_config(env={}))
    assert ip.threads == InferenceParams(**load_config(env={}).service("inference").params).threads
    assert steps == 8 and model.variant == "la_cfg"
    # narrow widths keep the test fast; everything else is the deployed policy's
    assert main(["--json", "--iters", "1", "--warmup", "0", "--down-dims", "16,32"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["threads"] == ip.threads and d["num_steps"] == 8 and d["deployed_case"] == "la_cfg_w1_ms"
    assert d["config"]["obs_dim"] == model.obs_dim and d["config"]["inference"]["guidance"] == ip.guidance
    assert d["dp_ms"] > 0 and d["la_cfg_w1_ms"] > 0
    assert (
        main(
            [
                "--json",
                "--iters",
                "1",
                "--warmup",
                "0",
                "--down-dims",
                "16,32",
                "--param",
                "inference.threads=1",
                "--param",
                "inference.num_steps=2",
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert d["threads"] == 1 and d["num_steps"] == 2


def test_image_cases_time_the_encoder_beside_the_low_dim_policy(capsys, monkeypatch):
    monkeypatch.delenv("LAGO_CONFIG", raising=False)
    argv = ["--json", "--iters", "1", "--warmup", "0", "--down-dims", "16,32", "--param", "inference.threads=1"]
    assert main([*argv, "--cameras", "ext0,wrist", "--image-size", "32", "--image-widths", "8,8"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["cameras"] == ["ext0", "wrist"] and d["image_size"] == 32 and d["image_widths"] == [8, 8]
    assert d["image_encode_ms"] > 0 and d["image_la_cfg_w1_ms"] > 0 and d["image_params_m"] > d["params_m"]
    assert d["image_ratio_w1"] == round(d["image_la_cfg_w1_ms"] / d["la_cfg_w1_ms"], 3)
