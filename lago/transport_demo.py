"""A two-process transport demo: a talker publishes action chunks at 10 Hz, a listener reports
rate and one-way latency. ``lago demo --transport`` runs both through ``lago up``."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Sequence

import numpy as np

from common.messages import PolicyChunk
from common.service import Service, ServiceContext, run_service

log = logging.getLogger("lago.transport_demo")


class Talker(Service):
    """Publish a 16x10 action chunk on chunk/policy at 10 Hz."""

    name = "demo_talker"

    async def run(self, ctx: ServiceContext) -> None:
        pub = ctx.transport.publisher(PolicyChunk)
        rate = float(self.params.get("rate_hz", 10.0))
        k = 0
        while not ctx.stopping.is_set():
            t = (k + np.arange(16)) * 0.1
            actions = np.zeros((16, 10), np.float32)
            actions[:, 0] = 0.5 + 0.1 * np.sin(t)
            actions[:, 1] = 0.1 * np.cos(t)
            actions[:, 2] = 0.2
            actions[:, 3], actions[:, 7], actions[:, 9] = 1.0, 1.0, 1.0
            pub.put(
                PolicyChunk(
                    request_id=k,
                    episode=0,
                    obs_step=k,
                    actions=actions,
                    goal=actions[-1, :3].copy(),
                    variant="demo",
                    model_id="demo",
                    inference_ms=0.0,
                )
            )
            k += 1
            try:
                await asyncio.wait_for(ctx.stopping.wait(), 1.0 / rate)
            except asyncio.TimeoutError:
                pass


class Listener(Service):
    """Subscribe chunk/policy and log rate and one-way latency once a second."""

    name = "demo_listener"

    async def run(self, ctx: ServiceContext) -> None:
        sub = ctx.transport.subscribe_async(PolicyChunk, maxsize=256)
        n, lat, last = 0, [], time.monotonic()
        while not ctx.stopping.is_set():
            msg = await sub.get(timeout=0.2)
            if msg is not None:
                n += 1
                ms = (time.monotonic_ns() - msg.stamp_ns) / 1e6
                lat.append(ms)
                ctx.latency.add("transport", ms)
            if time.monotonic() - last >= 1.0:
                if lat:
                    log.info(
                        "received %d chunks/s, one-way latency p50 %.3f ms (last request %d)",
                        n,
                        float(np.median(lat)),
                        msg.request_id if msg else -1,
                    )
                else:
                    log.info("waiting for chunks on %s", ctx.transport.key(PolicyChunk.TOPIC))
                n, lat, last = 0, [], time.monotonic()


def talker_main(argv: Sequence[str] | None = None) -> int:
    return run_service(Talker, argv)


def listener_main(argv: Sequence[str] | None = None) -> int:
    return run_service(Listener, argv)
