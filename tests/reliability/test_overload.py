"""Overload: requests faster than inference are coalesced to the newest (no queue), and the
executor's T_d estimate follows an injected inference latency."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from common.config import ZenohConfig
from common.messages import PolicyChunk, PolicyRequest
from common.transport import Transport
from tests.conftest import wait_until
from tests.reliability.stack import Stack

INJECT_MS = 300.0


@pytest.mark.timeout(120)
def test_requests_faster_than_inference_are_coalesced_to_the_newest(serve, router):
    inf = serve("inference", {"inference": {"params": {"inject_latency_ms": INJECT_MS, "threads": 1, "device": "cpu"}}})
    t = Transport(ZenohConfig(connect=[router]), robot_id="t1", service="overload")
    answers: list[tuple[float, PolicyChunk]] = []
    try:
        t.subscribe(PolicyChunk, lambda m: answers.append((time.monotonic(), m)))
        pub = t.publisher(PolicyRequest, block=True)  # all 150 must arrive for the counts below
        rng = np.random.default_rng(0)
        sent: list[tuple[float, int]] = []
        # 50 requests/s for 3 s against ~3 answers/s (inference + 300 ms injected latency)
        for rid in range(150):
            pub.put(
                PolicyRequest(
                    request_id=rid,
                    episode=0,
                    obs_step=rid,
                    obs=rng.normal(0, 0.1, (2, 22)).astype(np.float32),
                    future_actions=None,
                    deadline_step=rid + 15,
                )
            )
            sent.append((time.monotonic(), rid))
            time.sleep(0.02)
        t_end = time.monotonic()
        # after the burst at most the one request being served and the newest one are answered
        assert wait_until(lambda: answers and answers[-1][1].request_id == 149, 5), [a[1].request_id for a in answers]
        time.sleep(2 * INJECT_MS / 1e3)
        ids = [a[1].request_id for a in answers]
        assert ids == sorted(ids) and len(set(ids)) == len(ids)
        n = len(ids)
        assert 3 <= n <= 20, n
        # each answer was the newest request when inference picked it up: no backlog is worked off
        late = [a for a in answers if a[0] > t_end + 0.1]
        assert len(late) <= 2, [a[1].request_id for a in late]
        assert wait_until(lambda: inf.counter("rx/policy/request") == 150, 10), inf.telemetry[-1].counters
        # every request that was never served was superseded in the latest-only slot
        assert wait_until(lambda: inf.counter("superseded/policy/request") == 150 - n, 3), (
            inf.telemetry[-1].counters,
            n,
        )
        # telemetry is 1 Hz: wait for the snapshot that has the last answer in it
        assert wait_until(lambda: inf.counter("chunks") == n, 3), (inf.telemetry[-1].counters, n)
        assert max(m.gauges.get("queue_len", 0.0) for m in inf.telemetry) <= 1.0
        assert inf.proc.poll() is None
        print(f"coalescing: 150 sent at 50/s, {n} answered, {150 - n} superseded")
    finally:
        t.close()


@pytest.mark.timeout(120)
def test_t_d_rises_with_injected_inference_latency(tmp_path):
    with Stack(tmp_path, clock="realtime", episodes=1, inject_latency_ms=INJECT_MS, name="latency") as s:
        rec = s.rec

        assert wait_until(lambda: rec.accepted() >= 6, 90, 0.05), s.log_text()[-3000:]
        st = rec.last_state()
        deltas = [m.delta_last for _, m in rec.states if m.delta_last >= 0]
        inf = rec.last_telemetry("inference")
        s.stop()
    lat_ms = inf.latency["inference"].p50_ms + INJECT_MS
    print(
        f"T_d {st.t_d} with {INJECT_MS:.0f} ms injected (inference p50 {inf.latency['inference'].p50_ms:.0f} ms); "
        f"delta hist {st.delta_hist}"
    )
    # δ is at least the latency in steps (Δt = 100 ms), and T_d (ceil of the 90th percentile of δ)
    # follows it, far above the ~1-2 steps of the uninjected stack
    assert min(deltas[-5:]) >= math.floor(lat_ms / 100.0)
    assert st.t_d >= math.ceil(INJECT_MS / 100.0) + 1, (st.t_d, deltas)
    assert st.t_d == min(math.ceil(np.percentile(st_hist_deltas(st), 90) - 1e-9), 7), (st.t_d, st.delta_hist)
    assert st.counters["chunks_stale"] == 0


def st_hist_deltas(st) -> list[int]:
    """δ values of the executor's histogram (its window is the last 20; the episode is short)."""
    return [k for k, n in enumerate(st.delta_hist) for _ in range(n)]
