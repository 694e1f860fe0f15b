"""Transport over a real router on loopback: typed exchange between processes, garbage
tolerance, liveliness on SIGKILL, and the asyncio bridge."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import ZenohConfig
from common.messages import ExecState, PlannedChunk, PolicyChunk
from common.transport import Transport
from tests.conftest import wait_until

PEER = str(Path(__file__).resolve().parent / "peer_proc.py")


def chunk(i: int) -> PolicyChunk:
    a = np.full((16, 10), i / 100, np.float32)
    return PolicyChunk(
        request_id=i,
        episode=0,
        obs_step=i,
        actions=a,
        goal=a[0, :3].copy(),
        variant="la_cfg",
        model_id="m",
        inference_ms=1.0,
    )


def state(step: int) -> ExecState:
    z = np.zeros(3)
    return ExecState(
        episode=0,
        step=step,
        ee_pos=z,
        ee_vel=z,
        ee_acc=z,
        gripper=1.0,
        committed_start_step=step,
        committed=np.zeros((0, 10), np.float32),
        active_chunk=-1,
        delta_last=-1,
        t_d=0,
    )


@pytest.fixture
def client(router):
    t = Transport(ZenohConfig(connect=[router]), robot_id="t1", service="test")
    yield t
    t.close()


def test_two_processes_exchange_typed_messages(router, client):
    peer = subprocess.Popen([sys.executable, PEER, "echo", router])
    try:
        got: list[PlannedChunk] = []
        client.subscribe(PlannedChunk, got.append)
        pub = client.publisher(PolicyChunk)
        # the peer announces itself with a liveliness token once it is subscribed
        assert wait_until(
            lambda: any(True for _ in client.session.liveliness().get("lago/t1/alive/echo", timeout=0.3)), 20
        )
        for i in range(20):
            pub.put(chunk(i))
            time.sleep(0.005)
        assert wait_until(lambda: len(got) >= 20, 10), f"received {len(got)} of 20"
        assert [m.request_id for m in got] == list(range(20))
        assert all(m.source == "planner" and np.allclose(m.actions, i / 100) for i, m in enumerate(got))
        assert got[-1].seq == 20 and got[0].robot_id == "t1"
    finally:
        peer.terminate()
        peer.wait(10)


def test_subscriber_survives_garbage_and_counts_it(router, client):
    got: list[PolicyChunk] = []
    client.subscribe(PolicyChunk, got.append)
    sender = Transport(ZenohConfig(connect=[router]), robot_id="t1", service="sender")
    try:
        key = client.key(PolicyChunk.TOPIC)
        pub = sender.publisher(PolicyChunk)
        assert wait_until(lambda: (pub.put(chunk(0)), len(got) > 0)[1], 10)
        from common.codec import encode

        good = encode(chunk(1), robot_id="t1")
        bad = [
            b"",
            b"\x00\x01",
            good[:-3],
            good.replace(b"la_cfg", b"la_cfX")[:50],
            encode(chunk(1), robot_id="t1").replace(b"\xa6schema\x01", b"\xa6schema\x02"),
            encode(state(0), robot_id="t1"),  # the wrong type on this key
            encode(chunk(1), robot_id="zz"),
        ]  # another robot's message on our key
        nan_chunk = chunk(1).model_copy(update={"actions": np.full((16, 10), np.nan, np.float32)})
        bad.append(encode(nan_chunk, robot_id="t1"))
        for b in bad:
            sender.session.put(key, b)
        pub.put(chunk(7))
        assert wait_until(lambda: any(m.request_id == 7 for m in got), 10)
        assert wait_until(lambda: client.counters.get("rejected/chunk/policy") == len(bad), 5), (
            client.counters.snapshot()
        )
        assert all(np.isfinite(m.actions).all() for m in got)
    finally:
        sender.close()


def test_liveliness_delete_within_one_second_of_sigkill(router, client):
    events: list[tuple[str, float]] = []
    client.session.liveliness().declare_subscriber(
        "lago/t1/alive/*", lambda s: events.append((str(s.kind), time.monotonic())), history=True
    )
    peer = subprocess.Popen([sys.executable, PEER, "alive", router], stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout.readline().strip() == "ready"
        assert wait_until(lambda: any("PUT" in k for k, _ in events), 10), events
        t_kill = time.monotonic()
        peer.send_signal(signal.SIGKILL)
        assert wait_until(lambda: any("DELETE" in k for k, _ in events), 1.0), events
        t_del = next(t for k, t in events if "DELETE" in k)
        assert t_del - t_kill < 1.0
    finally:
        peer.kill()
        peer.wait(5)


def test_async_bridge_latest_only_and_bounded_fifo(router, client):
    sender = Transport(ZenohConfig(connect=[router]), robot_id="t1", service="sender")

    async def scenario() -> None:
        latest = client.subscribe_async(ExecState)  # a LATEST_ONLY topic
        fifo = client.subscribe_async(PolicyChunk, maxsize=4)
        # the chunks wait for a congested route (as the services' do): the check is of the
        # receiver's FIFO, not of drops at a loaded sender
        spub, cpub = sender.publisher(ExecState), sender.publisher(PolicyChunk, block=True)
        # wait for routes: publish until the first message arrives
        for i in range(200):
            spub.put(state(0))
            if await latest.get(timeout=0.05) is not None:
                break
        # the same for the FIFO topic: its route may come up later than the state topic's
        for i in range(200):
            cpub.put(chunk(999))  # probes (an id the check below does not use)
            if await fifo.get(timeout=0.05) is not None:
                break
        await asyncio.sleep(0.1)  # stragglers of the route probes land before the count starts
        while fifo.get_nowait() is not None:
            pass
        base = client.counters.get("rx/exec/state")
        base_rx, base_drop = client.counters.get("rx/chunk/policy"), client.counters.get("dropped/chunk/policy")
        for i in range(1, 51):
            spub.put(state(i))
        for i in range(10):
            cpub.put(chunk(i))
        # let the callback thread hand everything over without consuming
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and (
            client.counters.get("rx/chunk/policy") < base_rx + 10 or client.counters.get("rx/exec/state") < base + 50
        ):
            await asyncio.sleep(0.01)
        # ExecState is published with congestion control "drop": on a loaded machine the end of a
        # 50-put burst can be dropped at the sender. Re-send the newest until one arrives, so the
        # check below is of the receiver's latest-only queue, not of the sender's drops.
        for _ in range(100):
            if client.counters.get("rx/exec/state") >= base + 50:
                break
            n = client.counters.get("rx/exec/state")
            spub.put(state(50))
            t_end = time.monotonic() + 0.2
            while time.monotonic() < t_end and client.counters.get("rx/exec/state") == n:
                await asyncio.sleep(0.01)
            if client.counters.get("rx/exec/state") > n:
                break
        await asyncio.sleep(0.05)
        s = await latest.get(timeout=2)
        assert s is not None and s.step == 50 and len(latest) == 0
        ids = []
        while (m := fifo.get_nowait()) is not None:
            ids.append(m.request_id)
        assert ids == [6, 7, 8, 9]  # newest four kept, oldest dropped and counted
        assert client.counters.get("dropped/chunk/policy") - base_drop == 6

    try:
        asyncio.run(scenario())
    finally:
        sender.close()


def test_handler_exception_is_contained(router, client):
    calls = []

    def bad_handler(msg):
        calls.append(msg.request_id)
        raise RuntimeError("bug in a handler")

    client.subscribe(PolicyChunk, bad_handler)
    sender = Transport(ZenohConfig(connect=[router]), robot_id="t1", service="sender")
    try:
        pub = sender.publisher(PolicyChunk)
        assert wait_until(lambda: (pub.put(chunk(1)), len(calls) >= 3)[1], 10)
        assert client.counters.get("handler_errors/chunk/policy") >= 3
    finally:
        sender.close()


def test_publisher_refuses_other_types(client):
    pub = client.publisher(PolicyChunk)
    with pytest.raises(TypeError):
        pub.put(state(0))


def test_concurrent_publishers_keep_distinct_sequences(client):
    pub = client.publisher(PolicyChunk)
    seqs: list[int] = []
    lock = threading.Lock()

    def worker():
        for i in range(50):
            s = pub.put(chunk(i))
            with lock:
                seqs.append(s)

    ts = [threading.Thread(target=worker) for _ in range(4)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert sorted(seqs) == list(range(1, 201))


def test_threaded_publisher_sends_in_order_from_its_own_thread(router, client):
    """``threaded=True``: the caller only queues (never blocks on the route), a thread of the
    publisher's own sends, waiting instead of dropping: a burst arrives whole and in order."""
    sender = Transport(ZenohConfig(connect=[router]), robot_id="t1", service="sender")
    got: list[int] = []
    client.subscribe(PolicyChunk, lambda m: got.append(m.request_id))
    try:
        pub = sender.publisher(PolicyChunk, threaded=True)
        with pytest.raises(TypeError):
            pub.put(state(0))
        # wait for the route (probes carry id 999), then let the last probes land
        assert wait_until(lambda: (pub.put(chunk(999)), bool(got))[1], 10)
        time.sleep(0.2)
        t0 = time.perf_counter()
        for i in range(200):
            pub.put(chunk(i))
        queued_s = time.perf_counter() - t0
        assert wait_until(lambda: len([g for g in got if g != 999]) == 200, 10)
        assert [g for g in got if g != 999] == list(range(200))
        assert queued_s < 1.0  # queueing only: no encoding or sending on the caller's thread
    finally:
        sender.close()  # stops the thread (its undeclare) before the session closes
    assert not pub._thread.is_alive()
