"""Codec: round trips for every message type, and clear rejections of bad payloads."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.codec import DecodeError, decode, encode
from common.messages import (
    TOPICS,
    ClearFault,
    EpisodeEvent,
    ExecChunk,
    ExecState,
    FaultStatus,
    LatencyStats,
    Obstacle,
    PlannedChunk,
    PolicyChunk,
    PolicyRequest,
    Scene,
    Telemetry,
    TrajectoryMsg,
)

f32 = st.floats(-5, 5, width=32, allow_nan=False)
f64 = st.floats(-5, 5, allow_nan=False)
ints = st.integers(0, 2**31 - 1)  # ids, steps and episodes are int32 on the wire
name = st.text("abcdefghij_-.", min_size=1, max_size=12)


def acts(n_min=1, n_max=16):
    return st.integers(n_min, n_max).flatmap(lambda n: arrays(np.float32, (n, 10), elements=f32))


vec3 = arrays(np.float64, 3, elements=f64)
traj = st.integers(1, 8).flatmap(
    lambda n: st.builds(
        TrajectoryMsg,
        t0=st.floats(0, 1e4),
        durations=arrays(np.float64, n, elements=st.floats(0.1, 3)),
        coeffs=arrays(np.float64, (n, 10, 6), elements=f64),
    )
)
chunk_kw = dict(
    request_id=ints,
    episode=ints,
    obs_step=ints,
    actions=acts(),
    goal=arrays(np.float32, 3, elements=f32),
    variant=name,
    model_id=name,
    inference_ms=st.floats(0, 1e3),
)
planned_kw = dict(
    chunk_kw,
    source=st.sampled_from(["policy", "planner", "local_filter"]),
    trigger=name,
    plan_ms=st.floats(0, 1e3),
    plan_failed=st.booleans(),
)


def unit_quat():
    return arrays(np.float64, 4, elements=st.floats(0.1, 1)).map(lambda q: q / np.linalg.norm(q))


obstacle = st.one_of(
    st.builds(
        Obstacle,
        kind=st.just("box"),
        pos=vec3,
        quat=unit_quat(),
        size=arrays(np.float64, 3, elements=st.floats(0.01, 1)),
    ),
    st.builds(
        Obstacle,
        kind=st.just("sphere"),
        pos=vec3,
        quat=unit_quat(),
        size=arrays(np.float64, 1, elements=st.floats(0.01, 1)),
    ),
    st.builds(
        Obstacle,
        kind=st.sampled_from(["cylinder", "capsule"]),
        pos=vec3,
        quat=unit_quat(),
        size=arrays(np.float64, 2, elements=st.floats(0.01, 1)),
    ),
)

STRATEGIES = {
    PolicyRequest: st.builds(
        PolicyRequest,
        request_id=ints,
        episode=ints,
        obs_step=ints,
        obs=st.integers(1, 4).flatmap(lambda t: arrays(np.float32, (t, 20), elements=f32)),
        images=st.dictionaries(st.sampled_from(["ext0", "wrist"]), arrays(np.uint8, (2, 8, 8, 3)), max_size=2),
        future_actions=st.none() | acts(4, 4),
        deadline_step=ints,
    ),
    PolicyChunk: st.builds(PolicyChunk, **chunk_kw),
    PlannedChunk: st.builds(PlannedChunk, **planned_kw),
    ExecChunk: st.builds(
        ExecChunk,
        **planned_kw,
        trajectory=st.none() | traj,
        samples=acts(),
        refine_ms=st.floats(0, 1e3),
        refine_failed=st.booleans(),
    ),
    ExecState: st.builds(
        ExecState,
        episode=ints,
        step=ints,
        ee_pos=vec3,
        ee_vel=vec3,
        ee_acc=vec3,
        gripper=st.floats(0, 1),
        committed_start_step=ints,
        committed=acts(0, 16),
        committed_traj=st.none() | traj,
        active_chunk=st.integers(-1, 100),
        delta_last=st.integers(-1, 10),
        t_d=st.integers(0, 8),
        delta_hist=st.lists(st.integers(0, 100), max_size=8),
        counters=st.dictionaries(name, st.integers(0, 10**9), max_size=4),
    ),
    Scene: st.builds(
        Scene,
        scene_id=ints,
        obstacles=st.lists(obstacle, max_size=4),
        workspace_lo=vec3.map(lambda v: v / 2 - 2.6),
        workspace_hi=vec3.map(lambda v: v / 2 + 2.6),
    ),
    EpisodeEvent: st.builds(
        EpisodeEvent,
        event=st.sampled_from(["start", "end"]),
        episode=ints,
        task=name,
        seed=st.integers(-100, 100),
        outcome=st.none() | st.sampled_from(["success", "aborted"]),
        metrics=st.dictionaries(name, f64, max_size=4),
        reason=st.none() | st.text(max_size=300),
    ),
    FaultStatus: st.builds(
        FaultStatus,
        latched=st.booleans(),
        call=st.none() | name,
        kind=st.none() | name,
        reason=st.text(max_size=300),
        episode=st.integers(-1, 100),
    ),
    ClearFault: st.builds(ClearFault, operator=name, note=st.text(max_size=256)),
    Telemetry: st.builds(
        Telemetry,
        service=name,
        pid=ints,
        uptime_s=st.floats(0, 1e5),
        counters=st.dictionaries(name, ints, max_size=4),
        gauges=st.dictionaries(name, f64, max_size=3),
        latency=st.dictionaries(
            name,
            st.builds(LatencyStats, n=ints, p50_ms=st.floats(0, 10), p95_ms=st.floats(0, 10), p99_ms=st.floats(0, 10)),
            max_size=2,
        ),
    ),
}


def test_every_topic_has_a_strategy():
    assert set(STRATEGIES) == set(TOPICS.values())


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if hasattr(a, "__dict__") and hasattr(type(a), "model_fields"):
        return type(a) is type(b) and all(_equal(a.__dict__[k], b.__dict__[k]) for k in type(a).model_fields)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_round_trip(cls):
    @settings(max_examples=40, deadline=None)
    @given(STRATEGIES[cls], st.integers(0, 2**31), st.integers(0, 2**62))
    def check(msg, seq, stamp):
        back = decode(encode(msg, robot_id="r1", seq=seq, stamp_ns=stamp), cls)
        assert back.seq == seq and back.stamp_ns == stamp and back.robot_id == "r1"
        assert _equal(back.model_copy(update={"seq": msg.seq, "stamp_ns": msg.stamp_ns, "robot_id": msg.robot_id}), msg)

    check()


def _chunk(**kw) -> PolicyChunk:
    base = dict(
        request_id=1,
        episode=0,
        obs_step=0,
        actions=np.zeros((16, 10), np.float32),
        goal=np.zeros(3, np.float32),
        variant="la_cfg",
        model_id="m",
        inference_ms=1.0,
    )
    base.update(kw)
    return PolicyChunk(**base)


def _raw(msg) -> dict:
    from common.codec import _ext_hook

    return msgpack.unpackb(encode(msg), ext_hook=_ext_hook)


def _pack(d: dict) -> bytes:
    from common.codec import _to_wire

    return msgpack.packb(_to_wire(d), use_bin_type=True)


def test_arrays_decode_without_copy_and_read_only():
    back = decode(encode(_chunk()), PolicyChunk)
    assert not back.actions.flags.writeable  # a view into the received bytes


@pytest.mark.parametrize(
    "payload,field",
    [
        (b"", ""),
        (b"\xc1garbage", ""),
        (msgpack.packb([1, 2, 3]), ""),
        (msgpack.packb({"_type": "PolicyChunk", "schema": 2}), "schema"),
        (msgpack.packb({"_type": "ExecState", "schema": 1}), "_type"),
    ],
)
def test_garbage_gives_decode_error(payload, field):
    with pytest.raises(DecodeError) as ei:
        decode(payload, PolicyChunk)
    assert ei.value.field == field


def test_truncated_payloads_all_rejected():
    b = encode(_chunk())
    for cut in range(0, len(b) - 1, 7):
        with pytest.raises(DecodeError):
            decode(b[:cut], PolicyChunk)


@pytest.mark.parametrize(
    "mutate,field",
    [
        (lambda d: d.update(actions=np.zeros((16, 9), np.float32)), "actions"),
        (lambda d: d.update(actions=np.zeros((16, 10), np.float64)), "actions"),
        (lambda d: d.update(actions=np.full((16, 10), np.nan, np.float32)), "actions"),
        (lambda d: d.update(actions=np.full((16, 10), np.inf, np.float32)), "actions"),
        (lambda d: d.update(actions=np.full((16, 10), 1e9, np.float32)), "actions"),
        (lambda d: d.update(actions=np.zeros((10000, 10), np.float32)), "actions"),
        (lambda d: d.update(goal="north"), "goal"),
        (lambda d: d.update(request_id=-1), "request_id"),
        (lambda d: d.update(request_id="1"), "request_id"),
        (lambda d: d.update(inference_ms=float("nan")), "inference_ms"),
        (lambda d: d.pop("actions"), "actions"),
        (lambda d: d.update(extra_field=1), "extra_field"),
    ],
)
def test_bad_fields_are_named(mutate, field):
    d = _raw(_chunk())
    mutate(d)
    with pytest.raises(DecodeError) as ei:
        decode(_pack(d), PolicyChunk)
    assert ei.value.field == field, str(ei.value)
    assert field in str(ei.value)


def test_forbidden_dtype_and_bad_byte_count():
    import struct

    d = _raw(_chunk())
    dt = b"|O"
    d["goal"] = [0.0, 0.0, 0.0]  # arrays must arrive as arrays, not lists
    with pytest.raises(DecodeError) as ei:
        decode(_pack(d), PolicyChunk)
    assert ei.value.field == "goal"
    d["goal"] = np.zeros(3, np.float32)
    d["actions"] = msgpack.ExtType(1, struct.pack("<B2sB2I", 2, dt, 2, 16, 10) + bytes(160 * 8))
    with pytest.raises(DecodeError, match="not allowed"):
        decode(_pack(d), PolicyChunk)
    d["actions"] = msgpack.ExtType(1, struct.pack("<B3sB2I", 3, b"<f4", 2, 16, 10) + bytes(10))
    with pytest.raises(DecodeError, match="needs 640 bytes"):
        decode(_pack(d), PolicyChunk)


def test_obstacle_contract_checks():
    with pytest.raises(ValueError, match="unit"):
        Obstacle(kind="box", pos=[0, 0, 0], quat=[0.5, 0, 0, 0], size=[1, 1, 1])
    with pytest.raises(ValueError, match="needs 3"):
        Obstacle(kind="box", pos=[0, 0, 0], quat=[1, 0, 0, 0], size=[1])


def test_trajectory_pieces_must_match():
    with pytest.raises(ValueError, match="pieces"):
        TrajectoryMsg(t0=0, durations=np.ones(2), coeffs=np.zeros((3, 10, 6)))
