"""``lago eval`` stopped with SIGTERM takes its whole stack down (children run in own sessions)."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from tests.conftest import ROOT, wait_until


def _stack_pids(marker: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", marker], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _ps(pids: list[int]) -> str:
    if not pids:
        return ""
    return subprocess.run(
        ["ps", "-o", "pid,stat,args", "-p", ",".join(map(str, pids))], capture_output=True, text=True
    ).stdout


@pytest.mark.parametrize("started", [1, 5], ids=["while-starting", "running"])
def test_sigterm_stops_every_process_of_the_stack(tmp_path, started):
    runs = tmp_path / "runs"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lago.cli",
            "eval",
            "--episodes",
            "50",
            "--clock",
            "stepped",
            "--runs-dir",
            str(runs),
            "--name",
            "stopme",
            "--json",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    marker = str(runs / "stopme" / "stack.yaml")
    try:
        assert wait_until(lambda: len(_stack_pids(marker)) >= started, 60), "stack did not start"
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        assert proc.returncode == 130
        assert wait_until(lambda: not _stack_pids(marker), 15), _ps(_stack_pids(marker))
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _stack_pids(marker):
            subprocess.run(["kill", "-9", str(pid)])
