"""``lago eval`` run directories: two training runs' checkpoints of the same step get their own,
and a directory in use by a live evaluation is refused (two at once would delete and mix each
other's episode logs)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from lago.eval.run import EvalSpec, run_eval
from tests.conftest import ROOT


def test_training_checkpoints_of_two_runs_get_two_run_directories():
    a = EvalSpec(task="peg_insertion", checkpoint="runs/train/peg_dp/ckpt_0006000", planner="none")
    b = EvalSpec(task="peg_insertion", checkpoint="runs/train/peg_la_cfg/ckpt_0006000", planner="none")
    assert a.run_name() != b.run_name()
    assert a.run_name().startswith("peg_insertion_peg_dp_ckpt_0006000_none")
    # an exported checkpoint keeps its own name
    assert EvalSpec(checkpoint="checkpoints/pick_place_la_cfg").run_name().startswith("pick_place_pick_place_la_cfg_")


def test_a_run_directory_in_use_is_refused_and_a_stale_lock_taken_over(tmp_path):
    spec = EvalSpec(checkpoint=str(ROOT / "checkpoints" / "pick_place_la_cfg"), episodes=1)
    run_dir = tmp_path / spec.run_name()
    (run_dir / "episodes").mkdir(parents=True)
    kept = run_dir / "episodes" / "episode_0000.jsonl"
    kept.write_text("{}\n")
    (run_dir / ".lock").write_text(str(os.getpid()))  # a live process holds it
    with pytest.raises(RuntimeError, match="in use"):
        run_eval(spec, tmp_path, live=False)
    assert kept.exists()  # nothing of the other evaluation's was touched
    # a lock whose process is gone is taken over (and released when the run ends)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (run_dir / ".lock").write_text(dead.stdout.strip())
    from lago.eval import run as run_mod

    with run_mod._run_dir_lock(run_dir):
        assert (run_dir / ".lock").read_text() == str(os.getpid())
    assert not (run_dir / ".lock").exists()
