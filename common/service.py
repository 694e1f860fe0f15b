"""The service runtime every ``server.py`` runs on.

A service subclasses :class:`Service` and implements ``async run(ctx)``. The runtime gives it:
uvloop, SIGINT/SIGTERM handling (a clean stop: ``ctx.stopping`` is set, ``run`` is cancelled if
it does not return within the grace period), a Zenoh :class:`~common.transport.Transport`, a
liveliness token ``lago/<robot>/alive/<service>``, and ``telemetry/<service>`` published at 1 Hz
with counters (its own and the transport's: rx, tx, rejected, dropped), gauges and latency
percentiles. The session is closed on every exit path.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import os
import signal
import sys
import threading
import time
from typing import Any, Sequence

import numpy as np

from common.config import StackConfig, load_config
from common.messages import LatencyStats, Telemetry
from common.transport import Counters, Transport

log = logging.getLogger("lago.service")

__all__ = ["Service", "ServiceContext", "LatencyRecorder", "run_service", "setup_logging"]


class LatencyRecorder:
    """Latency samples per stage, over the most recent ``window`` samples."""

    def __init__(self, window: int = 1000):
        self._window = window
        self._d: dict[str, collections.deque[float]] = {}
        self._lock = threading.Lock()

    def add(self, name: str, ms: float) -> None:
        with self._lock:
            dq = self._d.get(name)
            if dq is None:
                dq = self._d[name] = collections.deque(maxlen=self._window)
            dq.append(float(ms))

    def stats(self) -> dict[str, LatencyStats]:
        with self._lock:
            items = {k: np.asarray(v) for k, v in self._d.items() if v}
        out = {}
        for k, a in items.items():
            p50, p95, p99 = np.percentile(a, [50, 95, 99])
            out[k] = LatencyStats(n=len(a), p50_ms=float(p50), p95_ms=float(p95), p99_ms=float(p99))
        return out


class ServiceContext:
    """What a running service sees: config, transport, stop flag and its telemetry sinks."""

    def __init__(self, name: str, config: StackConfig, transport: Transport, stopping: asyncio.Event):
        self.name = name
        self.config = config
        self.transport = transport
        self.stopping = stopping
        self.counters: Counters = transport.counters
        self.latency = LatencyRecorder()
        self.gauges: dict[str, float] = {}
        self.started = time.monotonic()

    def telemetry(self) -> Telemetry:
        return Telemetry(
            service=self.name,
            pid=os.getpid(),
            uptime_s=time.monotonic() - self.started,
            counters=self.counters.snapshot(),
            gauges={k: float(v) for k, v in self.gauges.items() if np.isfinite(v)},
            latency=self.latency.stats(),
        )


class Service:
    """Base class of a service. ``params`` is this service's ``services.<name>.params`` mapping."""

    name: str = "service"

    def __init__(self, config: StackConfig, params: dict[str, Any] | None = None):
        self.config = config
        self.params = dict(params if params is not None else config.service(self.name).params)

    async def run(self, ctx: ServiceContext) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        """Release non-Zenoh resources (called after ``run`` ends)."""


def setup_logging(name: str, level: str | None = None) -> None:
    logging.basicConfig(
        level=(level or os.environ.get("LAGO_LOG", "INFO")).upper(),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


async def _telemetry_loop(ctx: ServiceContext, period: float = 1.0) -> None:
    pub = ctx.transport.publisher(Telemetry, f"telemetry/{ctx.name}")
    while not ctx.stopping.is_set():
        try:
            pub.put(ctx.telemetry())
        except Exception:  # telemetry must never take the service down
            log.exception("telemetry publish failed")
        try:
            await asyncio.wait_for(ctx.stopping.wait(), period)
        except asyncio.TimeoutError:
            pass


async def _amain(service: Service, grace_s: float) -> int:
    loop = asyncio.get_running_loop()
    stopping = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stopping.set)
    transport = Transport(service.config, service=service.name)
    rc = 0
    try:
        transport.declare_alive()
        ctx = ServiceContext(service.name, service.config, transport, stopping)
        tele = asyncio.create_task(_telemetry_loop(ctx))
        main = asyncio.create_task(service.run(ctx))
        stop_wait = asyncio.create_task(stopping.wait())
        done, _ = await asyncio.wait({main, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
        stopping.set()
        if main not in done:
            try:
                await asyncio.wait_for(asyncio.shield(main), grace_s)
            except asyncio.TimeoutError:
                main.cancel()
        for t in (main, tele, stop_wait):
            if not t.done():
                t.cancel()
        results = await asyncio.gather(main, tele, stop_wait, return_exceptions=True)
        exc = results[0]
        if isinstance(exc, BaseException) and not isinstance(exc, asyncio.CancelledError):
            log.error("%s failed: %r", service.name, exc, exc_info=exc)
            rc = 1
    finally:
        try:
            service.close()
        finally:
            transport.close()
    log.info("%s stopped", service.name)
    return rc


def service_argparser(name: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"lago serve {name}", description=description)
    p.add_argument("--config", help="stack config file (YAML/TOML); default $LAGO_CONFIG or config/stack.yaml")
    p.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING")
    return p


def run_service(
    service_cls: type[Service],
    argv: Sequence[str] | None = None,
    *,
    parser: argparse.ArgumentParser | None = None,
    grace_s: float = 3.0,
) -> int:
    """Parse ``--config``, build the service and run it until SIGINT/SIGTERM. Returns the exit code.

    ``parser`` may add service-specific flags; the parsed namespace lands in ``params['_args']``.
    """
    parser = parser or service_argparser(service_cls.name, service_cls.__doc__ or service_cls.name)
    args = parser.parse_args(argv)
    setup_logging(service_cls.name, args.log_level)
    try:
        config = load_config(args.config)
    except (ValueError, FileNotFoundError) as exc:
        log.error("%s", exc)
        return 2
    params = dict(config.service(service_cls.name).params)
    params["_args"] = args
    try:
        service = service_cls(config, params)
    except (ValueError, FileNotFoundError) as exc:
        log.error("cannot start %s: %s", service_cls.name, exc)
        return 2
    try:
        import uvloop

        return uvloop.run(_amain(service, grace_s))
    except KeyboardInterrupt:
        return 130
