"""The remote GPU profile for real: two network namespaces joined by a veth pair, mutual TLS.

"robot" namespace (10.231.0.1): ``lago up --config <remote_gpu.yaml>`` = the router (mTLS listener
on tls/0.0.0.0:7447), robot_sim, planner and refiner (clients over TLS on loopback).
"gpu" namespace (10.231.0.2): ``lago serve inference`` alone, dialing tls/10.231.0.1:7447 with its
client certificate, exactly as config/remote_gpu.yaml documents. One stepped episode must finish.
From the gpu side, sessions with a certificate signed by another CA, with no client certificate,
or over plain TCP must not open; a valid one sees the robot host's services.

The stack file is config/remote_gpu.yaml with only test-sized changes (one short stepped episode
on the ideal arm, a tiny checkpoint, logs in the temp dir); certificates come from
scripts/make_certs.sh, used from the temp dir under the relative paths the profile names.
Everything lives in namespaces this test creates and deletes; nothing touches the host's network.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import yaml

from tests.deploy import ROOT, _env, probe, tiny_checkpoint

ROBOT_IP, GPU_IP = "10.231.0.1", "10.231.0.2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


@pytest.fixture
def namespaces():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    tag = str(os.getpid())[-6:]
    robot, gpu = f"lagorb{tag}", f"lagogp{tag}"
    r = _ip("netns", "add", robot)
    if r.returncode != 0:
        pytest.skip(f"cannot create network namespaces here (ip netns add: {r.stderr.strip()})")
    made = [robot]
    try:
        steps = [
            ("netns", "add", gpu),
            ("link", "add", f"lvr{tag}", "type", "veth", "peer", "name", f"lvg{tag}"),
            ("link", "set", f"lvr{tag}", "netns", robot),
            ("link", "set", f"lvg{tag}", "netns", gpu),
            ("-n", robot, "addr", "add", f"{ROBOT_IP}/24", "dev", f"lvr{tag}"),
            ("-n", gpu, "addr", "add", f"{GPU_IP}/24", "dev", f"lvg{tag}"),
            ("-n", robot, "link", "set", f"lvr{tag}", "up"),
            ("-n", gpu, "link", "set", f"lvg{tag}", "up"),
            ("-n", robot, "link", "set", "lo", "up"),
            ("-n", gpu, "link", "set", "lo", "up"),
        ]
        for st in steps:
            r = _ip(*st)
            if st[:2] == ("netns", "add") and r.returncode == 0:
                made.append(st[2])
            assert r.returncode == 0, f"ip {' '.join(st)}: {r.stderr}"
        yield robot, gpu
    finally:
        for ns in made:  # deleting a namespace deletes its end of the veth pair, and so the pair
            _ip("netns", "del", ns)


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(5)


def test_inference_on_a_remote_host_over_mtls(namespaces, tmp_path, tmp_path_factory):
    robot_ns, gpu_ns = namespaces
    ckpt = tiny_checkpoint(tmp_path_factory.getbasetemp())
    work = tmp_path
    r = subprocess.run(
        [
            "bash",
            str(ROOT / "scripts" / "make_certs.sh"),
            str(work / "certs"),
            f"robot-host,localhost,127.0.0.1,{ROBOT_IP}",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr

    cfg = yaml.safe_load((ROOT / "config" / "remote_gpu.yaml").read_text())
    cfg["router"]["config_file"] = str(ROOT / cfg["router"]["config_file"])
    cfg["services"]["robot_sim"]["params"].update(
        driver="ideal",
        driver_params={"time_limit_s": 4.0},
        obstacles=False,
        clock="stepped",
        delay=1,
        episodes=1,
        seed=1000,
        log_dir=str(work / "episodes"),
        wait_timeout_s=90.0,
        chunk_timeout_s=30.0,
    )
    cfg["services"]["inference"]["params"].update(checkpoint=str(ckpt), device="cpu", threads=1)
    stack = work / "stack.yaml"
    stack.write_text(yaml.safe_dump(cfg, sort_keys=False))
    assert cfg["services"]["inference"]["enabled"] is False  # the robot host does not run it

    gpu_env = {
        "LAGO_ZENOH__CONNECT": f"tls/{ROBOT_IP}:7447",
        "LAGO_ZENOH__TLS__CONNECT_CERTIFICATE": "certs/client-inference.pem",
        "LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY": "certs/client-inference-key.pem",
    }
    in_gpu = ["ip", "netns", "exec", gpu_ns]
    up = inf = None
    t0 = time.monotonic()
    try:
        with open(work / "robot.log", "w") as rlog, open(work / "gpu.log", "w") as glog:
            up = subprocess.Popen(
                [
                    "ip",
                    "netns",
                    "exec",
                    robot_ns,
                    sys.executable,
                    "-m",
                    "lago.cli",
                    "up",
                    "--config",
                    str(stack),
                    "--exit-with",
                    "robot_sim",
                ],
                cwd=work,
                env=_env(),
                stdout=rlog,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            # a valid client certificate from the gpu host: the session opens and sees the robot host
            seen: dict = {}
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and up.poll() is None:
                seen = probe(stack, gpu_env, in_gpu, cwd=work, timeout_ms=10000)
                if seen["opened"] and any(k.endswith("/robot_sim") for k in seen["alive"]):
                    break
            assert seen.get("opened") and any(k.endswith("/robot_sim") for k in seen["alive"]), (
                seen,
                _tail(work / "robot.log"),
            )
            # the same from a certificate of another CA, from no client certificate, over plain TCP
            rogue = probe(
                stack,
                {
                    **gpu_env,
                    "LAGO_ZENOH__TLS__CONNECT_CERTIFICATE": "certs/rogue-client.pem",
                    "LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY": "certs/rogue-client-key.pem",
                },
                in_gpu,
                cwd=work,
                timeout_ms=2500,
            )
            assert rogue["opened"] is False and "Unable to connect" in rogue["error"], rogue
            nocert = probe(
                stack, {**gpu_env, "LAGO_ZENOH__TLS__ENABLE_MTLS": "false"}, in_gpu, cwd=work, timeout_ms=2500
            )
            assert nocert["opened"] is False, nocert
            plain = probe(
                stack, {**gpu_env, "LAGO_ZENOH__CONNECT": f"tcp/{ROBOT_IP}:7447"}, in_gpu, cwd=work, timeout_ms=2500
            )
            assert plain["opened"] is False, plain

            inf = subprocess.Popen(
                [*in_gpu, sys.executable, "-m", "lago.cli", "serve", "inference", "--config", str(stack)],
                cwd=work,
                env={**_env(), **gpu_env},
                stdout=glog,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            try:
                rc = up.wait(timeout=150)
            except subprocess.TimeoutExpired:
                pytest.fail(
                    f"the episode did not finish: {_tail(work / 'robot.log')}\n--- gpu ---\n{_tail(work / 'gpu.log')}"
                )
        assert rc == 0, _tail(work / "robot.log")
        summary = json.loads((work / "episodes" / "episode_0000.json").read_text())
        assert summary["outcome"] in ("success", "failure", "timeout"), summary  # finished, not aborted
        assert summary["chunks"] >= 3, summary
        # the chunks were made on the gpu host: its inference answered over the veth link
        assert "Traceback" not in (work / "gpu.log").read_text(), _tail(work / "gpu.log")
        print(
            f"remote mTLS episode: {summary['outcome']}, {summary['chunks']:.0f} chunks, "
            f"{time.monotonic() - t0:.1f} s wall"
        )
    finally:
        _stop(inf)
        _stop(up)


def _tail(path, n: int = 4000) -> str:
    try:
        return path.read_text()[-n:]
    except OSError:
        return ""
