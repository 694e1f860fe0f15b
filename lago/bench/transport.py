"""``lago bench transport``: one-way latency of typed vs raw Zenoh messages between two processes.

Setup: a router-mode session in its own process on a free loopback port, a receiver process
(started with ``spawn``) and this process as the sender, both clients of the router. The typed
path publishes a ``chunk/policy`` message (16x10 float32 actions plus header) through
``TypedPublisher`` and the receiver decodes and validates it before stamping arrival; the raw
path publishes the same number of bytes with ``session.put``. Typed and raw messages alternate,
so both see the same machine load. One-way latency uses the host's monotonic clock (shared by
processes on one Linux host). Throughput: a burst of typed messages, counted at the receiver.

The sessions are the deployed ones: the stack file's ``zenoh`` settings and robot id (only the
endpoints are the benchmark's own loopback router), and the chunk publisher's congestion control
is the inference service's (BLOCK; the raw path uses the same). ``--config`` selects another
stack file; the JSON output lists what was used under ``config``.

``--images ext0,wrist`` sends an image ``policy/request`` instead (T_o = 2 frames per camera,
``--image-size`` pixels square, the low-dim observation and future actions of a real request):
what a visuomotor policy's request costs on the wire. The raw path again carries as many bytes.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from typing import Sequence

import numpy as np

RAW_TOPIC = "bench/raw"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chunk():
    from common.messages import PolicyChunk

    return PolicyChunk(
        request_id=1,
        episode=0,
        obs_step=0,
        actions=np.random.default_rng(0).uniform(-1, 1, (16, 10)).astype(np.float32),
        goal=np.zeros(3, np.float32),
        variant="la_cfg",
        model_id="bench",
        inference_ms=1.0,
    )


def image_request(cameras: Sequence[str], size: int = 96, n_obs: int = 2, obs_dim: int = 22):
    """A ``policy/request`` with ``n_obs`` random RGB frames per camera (incompressible, as camera
    noise makes real frames), an observation and future actions."""
    from common.messages import PolicyRequest

    rng = np.random.default_rng(0)
    return PolicyRequest(
        request_id=1,
        episode=0,
        obs_step=0,
        obs=rng.uniform(-1, 1, (n_obs, obs_dim)).astype(np.float32),
        images={c: rng.integers(0, 256, (n_obs, size, size, 3), dtype=np.uint8) for c in cameras},
        future_actions=rng.uniform(-1, 1, (4, 10)).astype(np.float32),
        deadline_step=10,
    )


def _message(cameras: Sequence[str], size: int):
    return image_request(cameras, size) if cameras else _chunk()


def _timed(fn, times: list):  # noqa: ANN001, ANN202
    def wrapper(*a, **k):  # noqa: ANN002, ANN003, ANN202
        t0 = time.perf_counter_ns()
        r = fn(*a, **k)
        times.append(time.perf_counter_ns() - t0)
        return r

    return wrapper


def _unvalidated_decode(data, cls):  # noqa: ANN001, ANN202
    """The floor: parse only, no validation (``--floor``; never used outside this benchmark)."""
    import msgpack

    from common.codec import _ext_hook

    obj = msgpack.unpackb(data, raw=False, ext_hook=_ext_hook)
    obj.pop("_type", None)
    return cls.model_construct(**obj)


def _receiver(
    endpoint: str,
    n_lat: int,
    n_burst: int,
    ready: mp.Event,
    out: mp.Queue,
    mode: str = "full",
    zenoh_cfg: dict | None = None,
    robot_id: str = "bench",
    images: bool = False,
) -> None:
    import common.transport as ct
    from common.config import ZenohConfig
    from common.messages import PolicyChunk, PolicyRequest
    from common.transport import Transport

    msg_type = PolicyRequest if images else PolicyChunk

    decode_ns: list[int] = []
    if mode == "floor":
        ct.decode = _unvalidated_decode
    elif mode == "breakdown":
        ct.decode = _timed(ct.decode, decode_ns)

    typed_lat: list[float] = []
    raw_lat: list[float] = []
    burst = {"n": 0, "t0": 0.0, "t1": 0.0}
    done = threading.Event()
    zc = ZenohConfig(**(zenoh_cfg or {})).model_copy(update={"mode": "client", "connect": [endpoint], "listen": []})
    t = Transport(zc, robot_id=robot_id, service="bench_rx")

    def on_typed(msg) -> None:  # noqa: ANN001 - PolicyChunk or PolicyRequest
        now = time.monotonic_ns()
        if msg.request_id == 1:
            typed_lat.append((now - msg.stamp_ns) / 1e3)
        elif msg.request_id == 2:
            if burst["n"] == 0:
                burst["t0"] = time.perf_counter()
            burst["n"] += 1
            burst["t1"] = time.perf_counter()
            if burst["n"] >= n_burst:
                done.set()

    def on_raw(sample) -> None:  # noqa: ANN001
        now = time.monotonic_ns()
        b = sample.payload.to_bytes()
        raw_lat.append((now - struct.unpack_from("<q", b)[0]) / 1e3)

    try:
        t.subscribe(msg_type, on_typed)
        t.session.declare_subscriber(t.key(RAW_TOPIC), on_raw)
        ready.set()
        # the burst ends when all arrived, or nothing more came for 1 s (DROP may shed some)
        deadline = time.monotonic() + 120.0
        while not done.wait(0.1) and time.monotonic() < deadline:
            if burst["n"] and time.perf_counter() - burst["t1"] > 1.0:
                break
        out.put(
            {
                "typed": typed_lat,
                "raw": raw_lat,
                "burst_n": burst["n"],
                "burst_s": max(burst["t1"] - burst["t0"], 1e-9),
                "decode_ns": decode_ns[:n_lat],
            }
        )
    finally:
        t.close()


def run(
    n: int = 2000,
    burst: int = 20000,
    rate_hz: float = 1000.0,
    mode: str = "full",
    stack=None,
    cameras: Sequence[str] = (),
    image_size: int = 96,
) -> dict:
    """Run the benchmark; returns the JSON dict described in the module docstring.

    ``mode``: "full" (the benchmark), "breakdown" (also time encode and decode where they run:
    adds ``encode_p50_us`` and ``decode_p50_us``) or "floor" (the receiver skips validation: the
    lower bound any validating codec is measured against; not a figure of the real path).
    ``stack``: the StackConfig whose zenoh settings and robot id are used (default: the one the
    services load). ``cameras``: send an image request with these cameras instead of a chunk.
    """
    from common.config import load_config

    stack = stack if stack is not None else load_config()
    zc_dump = stack.zenoh.model_dump()
    block = True  # services.inference.server publishes chunk/policy with BLOCK congestion control
    import common.transport as ct
    from common.codec import encode
    from common.messages import PolicyChunk, PolicyRequest
    from common.transport import Transport

    msg = _message(cameras, image_size)
    msg_type = PolicyRequest if cameras else PolicyChunk
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-m", "lago.cli", "router", "--listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    rx = ctx.Process(
        target=_receiver,
        args=(endpoint, n, burst, ready, out, mode, zc_dump, stack.robot_id, bool(cameras)),
        daemon=True,
    )
    encode_ns: list[int] = []
    plain_encode = ct.encode
    if mode == "breakdown":
        ct.encode = _timed(plain_encode, encode_ns)
    try:
        from lago.launcher import wait_for_port

        if not wait_for_port(endpoint, 10.0):
            raise RuntimeError("router did not start")
        rx.start()
        zc = stack.zenoh.model_copy(update={"mode": "client", "connect": [endpoint], "listen": []})
        tx = Transport(zc, robot_id=stack.robot_id, service="bench_tx")
        try:
            if not ready.wait(30.0):
                raise RuntimeError("receiver did not start")
            import zenoh

            pub = tx.publisher(msg_type, block=block)
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            raw_pub = tx.session.declare_publisher(tx.key(RAW_TOPIC), express=True, congestion_control=cc)
            size = len(encode(msg))
            filler = bytes(size - 8)
            time.sleep(0.5)  # routes to the new subscriber settle
            period = 1.0 / rate_hz
            nxt = time.perf_counter()
            for i in range(2 * n):
                if i % 2 == 0:
                    pub.put(msg)
                else:
                    raw_pub.put(struct.pack("<q", time.monotonic_ns()) + filler)
                nxt += period
                while time.perf_counter() < nxt:
                    pass
            time.sleep(0.2)
            burst_msg = msg.model_copy(update={"request_id": 2})
            for i in range(burst):
                pub.put(burst_msg)
                if i % 200 == 199:
                    time.sleep(0.0005)  # DROP congestion control: give the link room to drain
            res = out.get(timeout=90.0)
        finally:
            tx.close()
    finally:
        rx.join(5.0)
        if rx.is_alive():
            rx.kill()
        ct.encode = plain_encode
        router.terminate()
        try:
            router.wait(5.0)
        except subprocess.TimeoutExpired:
            router.kill()
    typed, raw = np.asarray(res["typed"]), np.asarray(res["raw"])
    if len(typed) < n * 0.5 or len(raw) < n * 0.5:
        raise RuntimeError(
            f"lost most messages (typed {len(typed)}/{n}, raw {len(raw)}/{n}): is the machine overloaded?"
        )
    out_d = {
        "typed_p50_us": float(np.percentile(typed, 50)),
        "typed_p99_us": float(np.percentile(typed, 99)),
        "raw_p50_us": float(np.percentile(raw, 50)),
        "raw_p99_us": float(np.percentile(raw, 99)),
        "ratio_p50": float(np.percentile(typed, 50) / np.percentile(raw, 50)),
        "msgs_per_s": float(res["burst_n"] / res["burst_s"]),
        "payload_bytes": size,
        "message": msg_type.TOPIC,
        "cameras": list(cameras),
        "image_size": int(image_size) if cameras else None,
        "n": int(min(len(typed), len(raw))),
        "lost_typed": int(n - len(typed)),
        "lost_raw": int(n - len(raw)),
        "burst_received": int(res["burst_n"]),
        "burst_sent": burst,
        "mode": mode,
        "config": {
            "robot_id": stack.robot_id,
            "zenoh": {k: v for k, v in zc_dump.items() if k not in ("connect", "listen")},
            "chunk_congestion": "block" if block else "drop",
            "express": True,
        },
    }
    if mode == "breakdown":
        out_d["encode_p50_us"] = float(np.percentile(encode_ns[:n], 50) / 1e3) if encode_ns else float("nan")
        dec = res.get("decode_ns") or []
        out_d["decode_p50_us"] = float(np.percentile(dec, 50) / 1e3) if dec else float("nan")
    return out_d


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lago bench transport", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-n", type=int, default=None, help="latency samples per path (default 2000; 300 with --images)")
    p.add_argument(
        "--burst", type=int, default=None, help="messages in the throughput burst (default 20000; 300 with --images)"
    )
    p.add_argument(
        "--rate", type=float, default=None, help="send rate of the latency phase, Hz (default 1000; 50 with --images)"
    )
    p.add_argument(
        "--images",
        default="",
        help="send an image policy/request with these cameras (e.g. ext0,wrist) instead of a chunk",
    )
    p.add_argument("--image-size", type=int, default=96, help="image side in pixels with --images (default 96)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--breakdown", action="store_true", help="also time encode (sender) and decode (receiver) in place")
    g.add_argument(
        "--floor",
        action="store_true",
        help="diagnostic: the receiver parses without validating (the floor a validating codec can reach)",
    )
    p.add_argument(
        "--config",
        help="stack config whose zenoh settings are used (default: $LAGO_CONFIG or "
        "config/stack.yaml, as the services load it)",
    )
    args = p.parse_args(argv)
    from common.config import load_config

    try:
        stack = load_config(args.config)
    except (ValueError, FileNotFoundError) as exc:
        print(f"lago bench transport: {exc}", file=sys.stderr)
        return 2
    cameras = tuple(c for c in args.images.split(",") if c)
    if cameras and not 8 <= args.image_size <= 256:
        p.error("--image-size must be within 8..256 (the request's image bound)")
    rate = args.rate if args.rate is not None else (50.0 if cameras else 1000.0)
    # image requests are ~10^5 bytes each: fewer of them keep the run to seconds
    n = args.n if args.n is not None else (300 if cameras else 2000)
    burst = args.burst if args.burst is not None else (300 if cameras else 20000)
    mode = "breakdown" if args.breakdown else "floor" if args.floor else "full"
    r = run(n, burst, rate, mode, stack=stack, cameras=cameras, image_size=args.image_size)
    r["config"]["stack"] = args.config or os.environ.get("LAGO_CONFIG") or "config/stack.yaml"
    if args.json:
        print(json.dumps(r))
    else:
        print(
            f"{r['message']} payload {r['payload_bytes']} B, {r['n']} samples per path, machine: {os.cpu_count()} cores"
        )
        print(f"{'path':<8}{'p50 us':>10}{'p99 us':>10}")
        print(f"{'typed':<8}{r['typed_p50_us']:>10.1f}{r['typed_p99_us']:>10.1f}")
        print(f"{'raw':<8}{r['raw_p50_us']:>10.1f}{r['raw_p99_us']:>10.1f}")
        if "encode_p50_us" in r:
            print(f"encode p50 {r['encode_p50_us']:.1f} us (sender), decode p50 {r['decode_p50_us']:.1f} us (receiver)")
        if r["mode"] == "floor":
            print("floor mode: the typed path was NOT validated")
        print(
            f"ratio p50 {r['ratio_p50']:.2f}; typed throughput {r['msgs_per_s']:.0f} msg/s "
            f"({r['burst_received']}/{r['burst_sent']} received)"
        )
    return 0
