"""Deployment tests: compose, the remote GPU host over mTLS, access control, the ideal-arm driver.

Shared helpers: a tiny policy checkpoint (trained here in seconds; the stack only needs one that
loads and answers, not one that succeeds) and a session probe run as a separate process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_CHECKPOINT = ROOT / "checkpoints" / "pick_place_la_cfg"


def _env() -> dict[str, str]:
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def tiny_checkpoint(base: Path) -> Path:
    """The shipped checkpoint if there is one, else a 20-step model on a 3-episode dataset (cached in ``base``)."""
    if SHIPPED_CHECKPOINT.exists():
        return SHIPPED_CHECKPOINT
    out = base / "tiny_ckpt"
    if (out / "done").exists():
        return out
    data = base / "tiny_data"
    lago = [sys.executable, "-m", "lago.cli"]
    subprocess.run(
        [*lago, "collect", "--task", "pick_place", "--episodes", "3", "--out", str(data), "--force", "--json"],
        cwd=ROOT,
        env=_env(),
        check=True,
        capture_output=True,
        timeout=120,
    )
    subprocess.run(
        [
            *lago,
            "train",
            "--task",
            "pick_place",
            "--variant",
            "la_cfg",
            "--data",
            str(data),
            "--steps",
            "20",
            "--down-dims",
            "32,64",
            "--out",
            str(out),
            "--threads",
            "1",
            "--no-progress",
            "--json",
        ],
        cwd=ROOT,
        env=_env(),
        check=True,
        capture_output=True,
        timeout=120,
    )
    (out / "done").write_text("ok")
    return out


PROBE = """
import json, sys, time
from common.config import load_config
from common.transport import open_session
cfg = load_config(sys.argv[1])
zc = cfg.zenoh.model_copy(update={"extra": {**cfg.zenoh.extra, "connect/timeout_ms": int(sys.argv[2])}})
t0 = time.monotonic()
try:
    s = open_session(zc)
except Exception as exc:
    print(json.dumps({"opened": False, "error": str(exc)[:300], "s": time.monotonic() - t0}))
    sys.exit(0)
try:
    alive = sorted(str(r.ok.key_expr) for r in s.liveliness().get(f"lago/{cfg.robot_id}/alive/*", timeout=2.0)
                   if r.ok is not None)
finally:
    s.close()
print(json.dumps({"opened": True, "alive": alive, "s": time.monotonic() - t0}))
"""


def probe(
    config: Path, env: dict[str, str], prefix: list[str] | None = None, cwd: Path | None = None, timeout_ms: int = 3000
) -> dict:
    """Open a session from ``config`` (plus ``LAGO_*`` in ``env``) in a fresh process; list live services."""
    cmd = [*(prefix or []), sys.executable, "-c", PROBE, str(config), str(timeout_ms)]
    r = subprocess.run(
        cmd, cwd=cwd or ROOT, env={**_env(), **env}, capture_output=True, text=True, timeout=timeout_ms / 1000 + 30
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"probe printed nothing (rc {r.returncode}): {r.stderr[-1500:]}"
    return json.loads(lines[-1])
