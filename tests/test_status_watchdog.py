"""``lago status`` shows robot_sim's driver watchdog line from its telemetry."""

from lago.status import watchdog_line


def _lat(p50, p99):
    return {"n": 100, "p50_ms": p50, "p95_ms": p99, "p99_ms": p99}


def test_watchdog_line_lists_calls_over_budget_and_a_latched_fault():
    tele = {
        "latency": {
            "driver_read_state": _lat(0.02, 0.1),
            "driver_command": _lat(0.05, 31.0),
            "inference": _lat(80, 90),
        },
        "counters": {"driver_over_budget": 7},
        "gauges": {"fault_latched": 1.0},
    }
    line = watchdog_line(tele)
    assert line == (
        "driver watchdog (p50/p99): command 0.05/31.00ms, read_state 0.02/0.10ms; over budget 7; "
        "FAULT LATCHED (lago clear-fault)"
    )
    tele["gauges"]["fault_latched"] = 0.0
    assert not watchdog_line(tele).endswith("(lago clear-fault)")
    assert watchdog_line({"latency": {"plan": _lat(1, 2)}}) == ""  # a service without a driver
