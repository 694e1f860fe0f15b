"""lago bench training times full training steps per batch size and convolution path."""

from __future__ import annotations

import json

from lago.bench.training import main
from services.inference.model import GemmConv1d


def test_reports_every_case_and_restores_the_gemm_path(capsys):
    assert main(["--json", "--iters", "1", "--warmup", "0", "--batches", "2,3", "--down-dims", "16,32"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d["cases"]) == {"b2_gemm", "b2_native", "b3_gemm", "b3_native"}
    assert all(c["ms_per_step"] > 0 and c["samples_per_s"] > 0 for c in d["cases"].values())
    assert set(d["gemm_speedup"]) == {"2", "3"} and d["threads"] == 1
    assert GemmConv1d.cpu_gemm is True


def test_bad_sizes_are_a_clear_error(capsys):
    assert main(["--batches", "0", "--iters", "1"]) == 2
    assert "batch size" in capsys.readouterr().err
