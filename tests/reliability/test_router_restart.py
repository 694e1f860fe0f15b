"""The Zenoh router is SIGKILLed and started again on the same port: every service reconnects
and the pipeline resumes (new chunks executed, telemetry from every service) within 5 s."""

from __future__ import annotations

import time

import pytest

from lago.launcher import wait_for_port
from tests.conftest import wait_until
from tests.reliability.stack import SERVICES, Stack


@pytest.mark.timeout(120)
def test_services_reconnect_after_a_router_restart(tmp_path):
    with Stack(tmp_path, clock="realtime", episodes=2, own_router=True, name="router") as s:
        rec = s.rec

        assert wait_until(lambda: rec.accepted() >= 3, 90, 0.05), s.log_text()[-3000:]
        pids = {name: s.pid(name) for name in SERVICES}
        st_kill = rec.last_state()
        s.kill_router()
        t_kill = time.monotonic()
        # the pipeline really stops: nothing reaches the probe while the router is down
        time.sleep(1.0)
        s.start_router()
        assert wait_for_port(s.endpoint, 15), "router did not come back"
        t_back = time.monotonic()
        acc_back = rec.accepted()

        def resumed() -> bool:
            st = rec.last_state()
            return (
                st is not None
                and st.counters.get("chunks_accepted", 0) > acc_back
                and all(rec.telemetry_since(name, t_back) for name in SERVICES)
            )

        ok = wait_until(resumed, 5.0, 0.02)
        t_ok = time.monotonic()
        firsts = {name: min((t for t, _ in rec.telemetry[name] if t >= t_back), default=None) for name in SERVICES}
        states = rec.states_since(t_back)
        t_chunk = next((t for t, m in states if m.counters.get("chunks_accepted", 0) > acc_back), None)
        print(
            "router down %.2f s; after it was back: telemetry %s, first new chunk %s s"
            % (
                t_back - t_kill,
                {k: None if v is None else round(v - t_back, 2) for k, v in firsts.items()},
                None if t_chunk is None else round(t_chunk - t_back, 2),
            )
        )
        assert ok, (firsts, t_chunk, s.log_text()[-3000:])
        assert t_ok - t_back <= 5.0
        # nobody crashed or was restarted: the same processes reconnected
        assert {name: s.pid(name) for name in SERVICES} == pids
        st = rec.last_state()
        assert st.episode == st_kill.episode and st.step > st_kill.step
        s.stop()
