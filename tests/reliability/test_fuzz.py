"""Bad input on every topic the services subscribe to, while a stepped episode runs.

At least 10,000 payloads per topic: truncated msgpack, random bytes, wrong types and shapes,
NaN/Inf, huge arrays, wrong schema versions, wrong ``_type``, malformed array extensions,
valid-looking messages with a wrong robot id, and replays of the real traffic (exact duplicates,
re-sequenced copies, stale older messages). The payloads are built with this file's own
implementation of the wire format (docs/PROTOCOL.md) from a seeded numpy RNG.

Asserted: no service crashes or restarts; each invalid payload is counted once as
``rejected/<topic>`` by every service that subscribes to the topic; every replay is ignored
(``stale/<topic>`` in the services, ``duplicate``/``old`` in the executor); and the episode's
outcome and executed commands are identical to a clean run with the same seed.
"""

from __future__ import annotations

import json
import struct
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from common import messages as M
from common.codec import decode, encode
from tests.conftest import wait_until
from tests.reliability.stack import Stack

ROBOT = "eval"
PER_TOPIC = 10_000
REPLAYS = 300  # of the PER_TOPIC payloads of a topic, this many are replays of real messages
TOPICS: dict[str, type[M.Message]] = {
    "policy/request": M.PolicyRequest,
    "chunk/policy": M.PolicyChunk,
    "chunk/planned": M.PlannedChunk,
    "chunk/exec": M.ExecChunk,
    "exec/state": M.ExecState,
    "scene": M.Scene,
}
#: who subscribes to what (each counts its own rejections)
RECEIVERS = {
    "policy/request": ["inference"],
    "chunk/policy": ["planner"],
    "chunk/planned": ["refiner"],
    "chunk/exec": ["robot_sim"],
    "exec/state": ["planner", "refiner"],
    "scene": ["planner"],
}


# --------------------------------------------------------------------------- the wire format


def _ext(a: np.ndarray, code: int = 1) -> msgpack.ExtType:
    a = np.ascontiguousarray(a)
    dt = a.dtype.str
    return msgpack.ExtType(
        code, bytes([len(dt)]) + dt.encode() + bytes([a.ndim]) + struct.pack(f"<{a.ndim}I", *a.shape) + a.tobytes()
    )


_EXT_CACHE: dict[int, tuple[np.ndarray, msgpack.ExtType]] = {}  # the templates' arrays, packed once


def _default(o):
    if isinstance(o, np.ndarray):
        hit = _EXT_CACHE.get(id(o))
        if hit is not None and hit[0] is o:
            return hit[1]
        return _ext(o)
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True, default=_default)


def f4(*shape, v=0.0):
    return np.full(shape, v, np.float32)


def f8(*shape, v=0.0):
    return np.full(shape, v, np.float64)


def templates() -> dict[str, dict]:
    """A valid message of each type (as a wire dict) that no real request could match."""
    hdr = {"schema": 1, "robot_id": ROBOT, "seq": 1, "stamp_ns": 1}
    act = np.tile(np.r_[0.5, 0, 0.3, 1, 0, 0, 0, 1, 0, 0.5].astype(np.float32), (16, 1))
    chunk = {
        "_type": "PolicyChunk",
        **hdr,
        "request_id": 10**6,
        "episode": 10**6,
        "obs_step": 0,
        "actions": act,
        "goal": f4(3, v=0.4),
        "variant": "la_cfg",
        "model_id": "m",
        "inference_ms": 1.0,
    }
    planned = {
        **chunk,
        "_type": "PlannedChunk",
        "source": "policy",
        "trigger": "free",
        "plan_ms": 1.0,
        "plan_failed": False,
    }
    exe = {
        **planned,
        "_type": "ExecChunk",
        "trajectory": {"t0": 0.0, "durations": f8(15, v=1.0), "coeffs": f8(15, 10, 6)},
        "samples": act.copy(),
        "refine_ms": 1.0,
        "refine_failed": False,
    }
    req = {
        "_type": "PolicyRequest",
        **hdr,
        "request_id": 10**6,
        "episode": 10**6,
        "obs_step": 0,
        "obs": f4(2, 22),
        "images": {},
        "future_actions": act[:4].copy(),
        "deadline_step": 15,
    }
    state = {
        "_type": "ExecState",
        **hdr,
        "episode": 10**6,
        "step": 0,
        "ee_pos": f8(3, v=0.4),
        "ee_vel": f8(3),
        "ee_acc": f8(3),
        "gripper": 0.5,
        "committed_start_step": 0,
        "committed": act[:8].copy(),
        "committed_traj": None,
        "active_chunk": -1,
        "delta_last": -1,
        "t_d": 1,
        "delta_hist": [0, 1],
        "counters": {"ticks": 1},
    }
    scene = {
        "_type": "Scene",
        **hdr,
        "scene_id": 10**6,
        "obstacles": [
            {"kind": "box", "pos": np.array([0.5, 0.0, 0.1]), "quat": np.array([1.0, 0, 0, 0]), "size": f8(3, v=0.05)}
        ],
        "workspace_lo": np.array([0.25, -0.45, 0.02]),
        "workspace_hi": np.array([0.8, 0.45, 0.6]),
    }
    return {
        "chunk/policy": chunk,
        "chunk/planned": planned,
        "chunk/exec": exe,
        "policy/request": req,
        "exec/state": state,
        "scene": scene,
    }


# --------------------------------------------------------------------------- mutations


def _copy(o):
    """Copy the containers of a wire dict; arrays are shared (mutations replace them, never write)."""
    if isinstance(o, dict):
        return {k: _copy(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_copy(v) for v in o]
    return o


def _pick(rng: np.random.Generator, items: list, cum: np.ndarray):
    return items[int(np.searchsorted(cum, rng.random() * cum[-1], side="right"))]


KINDS = [
    "truncate",
    "random",
    "wrong_type",
    "array",
    "schema",
    "type",
    "extra",
    "missing",
    "robot_id",
    "bitflip",
    "not_map",
    "negative",
    "long_str",
    "ext_code",
]
KIND_CUM = np.cumsum([0.1, 0.05, 0.12, 0.2, 0.05, 0.05, 0.05, 0.05, 0.08, 0.1, 0.03, 0.05, 0.03, 0.04])

WRONG = ["x", "", 1.5, -1, 2**64 - 1, None, True, [1, 2], {"a": 1}, b"\x00\x01", [], {}]
ARRAY_KINDS = ["shape", "dtype", "nonfinite", "bounds", "huge", "as_list", "bad_ext"]
ARRAY_CUM = np.cumsum([0.27, 0.2, 0.2, 0.15, 0.01, 0.07, 0.1])


def _arrays(d: dict) -> list[tuple[dict, str]]:
    out = [(d, k) for k, v in d.items() if isinstance(v, np.ndarray)]
    for v in d.values():
        if isinstance(v, dict):
            out += _arrays(v)
        elif isinstance(v, list):
            out += [x for o in v if isinstance(o, dict) for x in _arrays(o)]
    return out


def mutate(rng: np.random.Generator, tpl: dict, topic: str) -> bytes:
    kind = _pick(rng, KINDS, KIND_CUM)
    d = _copy(tpl)
    keys = [k for k in d if k != "_type"]
    if kind == "truncate":
        raw = pack(d)
        return raw[: int(rng.integers(0, len(raw)))]
    if kind == "random":
        return rng.bytes(int(rng.integers(0, 300)))
    if kind == "wrong_type":
        d[keys[int(rng.integers(len(keys)))]] = WRONG[int(rng.integers(len(WRONG)))]
    elif kind == "array":
        holder, k = _arrays(d)[int(rng.integers(len(_arrays(d))))]
        a = holder[k]
        ak = _pick(rng, ARRAY_KINDS, ARRAY_CUM)
        if ak == "shape":
            shape = list(a.shape) or [1]
            shape[int(rng.integers(len(shape)))] += int(rng.integers(1, 4))
            if rng.random() < 0.3:
                shape = shape + [1]
            holder[k] = np.zeros(shape, a.dtype)
        elif ak == "dtype":
            holder[k] = a.astype(
                rng.choice([np.float16, np.int32, np.uint8, np.float64 if a.dtype == np.float32 else np.float32])
            )
        elif ak == "nonfinite":
            b = a.astype(a.dtype, copy=True)
            if b.size == 0 or b.dtype.kind != "f":
                holder[k] = np.array([np.nan, np.inf])
            else:
                b.flat[int(rng.integers(b.size))] = rng.choice([np.nan, np.inf, -np.inf])
                holder[k] = b
        elif ak == "bounds":
            b = a.astype(np.float64) + rng.choice([-1, 1]) * 10.0 ** rng.uniform(4, 30)
            holder[k] = b.astype(a.dtype) if np.isfinite(b.astype(a.dtype)).all() else b
        elif ak == "huge":  # just past the largest element cap of any field (65,536)
            inner = int(np.prod(a.shape[1:])) if a.ndim > 1 else 1
            holder[k] = np.zeros((65_536 // inner + 1,) + a.shape[1:], a.dtype)
        elif ak == "as_list":
            holder[k] = a.tolist()
        else:  # malformed array extension: lies about its length or dtype
            raw = _ext(a).data
            bad = rng.choice(["short", "dtype", "ndim"])
            if bad == "short":
                raw = raw[: max(1, len(raw) - int(rng.integers(1, 8)))]
            elif bad == "dtype":
                raw = bytes([2]) + b"|O" + raw[1 + raw[0] :]
            else:
                raw = raw[: 1 + raw[0]] + bytes([200]) + raw[2 + raw[0] :]
            holder[k] = msgpack.ExtType(1, raw)
    elif kind == "schema":
        d["schema"] = rng.choice([0, 2, -1, 99]) if rng.random() < 0.7 else "1"
    elif kind == "type":
        d["_type"] = rng.choice(
            [
                n
                for n in (
                    "PolicyRequest",
                    "PolicyChunk",
                    "PlannedChunk",
                    "ExecChunk",
                    "ExecState",
                    "Scene",
                    "Telemetry",
                    "EpisodeEvent",
                    "",
                    "Pickle",
                )
                if n != d["_type"]
            ]
        )
    elif kind == "extra":
        d["unexpected_" + str(int(rng.integers(100)))] = 1
    elif kind == "missing":
        del d[keys[int(rng.integers(len(keys)))]]
    elif kind == "robot_id":  # valid in every other respect: the transport must refuse it
        d["robot_id"] = rng.choice(["other", "", "r1", ROBOT + "x"])
        d["stamp_ns"] = time.monotonic_ns() + 10**15
    elif kind == "bitflip":
        raw = bytearray(pack(d))
        for _ in range(int(rng.integers(1, 4))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        return bytes(raw)
    elif kind == "not_map":
        return pack([[1, 2, 3], 42, d["_type"], None, [d["_type"], d["seq"]]][int(rng.integers(5))])
    elif kind == "negative":
        ints = [k for k in keys if isinstance(d[k], int) and not isinstance(d[k], bool) and k != "schema"]
        d[ints[int(rng.integers(len(ints)))]] = -int(rng.integers(2, 10**6))
    elif kind == "long_str":
        strs = [k for k in keys if isinstance(d[k], str)]
        d[strs[int(rng.integers(len(strs)))]] = "x" * 200
    else:  # an extension type the codec does not know
        holder, k = _arrays(d)[0]
        holder[k] = msgpack.ExtType(int(rng.integers(2, 100)), b"\x00" * 8)
    return pack(d)


def is_invalid(payload: bytes, cls: type[M.Message]) -> bool:
    """True when a subscriber's transport must reject ``payload`` (codec error or foreign robot id)."""
    try:
        msg = decode(payload, cls)
    except Exception:
        return True
    return msg.robot_id != ROBOT


def build_invalid(seed: int) -> dict[str, list[bytes]]:
    rng = np.random.default_rng(seed)
    tpls = templates()
    for topic, cls in TOPICS.items():  # the templates are valid messages (else the test proves nothing)
        decode(pack(tpls[topic]), cls)
        for holder, k in _arrays(tpls[topic]):
            _EXT_CACHE[id(holder[k])] = (holder[k], _ext(holder[k]))
    out: dict[str, list[bytes]] = {}
    for topic, cls in TOPICS.items():
        lst: list[bytes] = []
        while len(lst) < PER_TOPIC - REPLAYS:
            p = mutate(rng, tpls[topic], topic)
            if is_invalid(p, cls):  # a mutation that happens to be valid would be a spoof: not sent
                lst.append(p)
        out[topic] = lst
    return out


# --------------------------------------------------------------------------- the test


def run_episode(tmp_path, name: str, fuzz: dict[str, list[bytes]] | None, seed: int = 7):
    """Episode 0 of a stepped run; with ``fuzz``, the payloads are published while it runs.

    The fuzzed run goes on into a second episode, so that every service (robot_sim included)
    is still up, publishing telemetry, while the counts are checked.
    """
    episodes = 1 if fuzz is None else 2
    # an episode long enough to fuzz through: with the obstacles and no planner the policy runs
    # into the pillar and times out (30 s of sim time), where a clean grasp ends in a few seconds
    extra = {"robot_sim": {"obstacles": True}, "planner": {"mode": "none"}}
    # pressing against the pillar is a following error: its stop would end the episode early,
    # so its bound is put out of reach here (the stop has its own tests)
    with Stack(
        tmp_path,
        clock="stepped",
        episodes=episodes,
        seed=1000,
        name=name,
        stop_with_robot=False,
        extra_params=extra,
        config={"limits": {"following_error_m": 5.0}},
    ) as s:
        rec = s.rec
        assert wait_until(lambda: rec.last_state() is not None, 90, 0.02), s.log_text()[-3000:]
        pids = {n: s.pid(n) for n in ("robot_sim", "inference", "planner", "refiner")}
        sent = {t: {"invalid": 0, "replay": 0} for t in TOPICS}
        summary_path = s.log_dir / "episode_0000.json"
        if fuzz is not None:
            fuzz_into(s, fuzz, sent, np.random.default_rng(seed))
            assert s.alive("robot_sim") and not summary_path.exists(), (
                "episode 0 ended before the fuzzing did: nothing was tested while it ran"
            )
            assert wait_until(summary_path.exists, 120, 0.1), "episode 0 did not finish"
            check_counts(s, sent)
            for n, pid in pids.items():  # every service is the same process, alive
                assert s.pid(n) == pid, f"{n} died"
            s.stop()
        assert wait_until(lambda: not s.alive("robot_sim"), 120, 0.1), "the episode did not finish"
        for n in ("inference", "planner", "refiner"):
            assert s.pid(n) == pids[n], f"{n} died"
        assert all(c.restarts == 0 for c in s.launcher.children), {c.spec.name: c.restarts for c in s.launcher.children}
        assert s.launcher.child("robot_sim").proc.returncode == 0, s.log_text()[-3000:]
        summary = json.loads(summary_path.read_text())
        return (
            summary,
            s.episode_log(0),
            {
                n: (rec.last_telemetry(n).counters if rec.last_telemetry(n) else {})
                for n in ("robot_sim", "inference", "planner", "refiner")
            },
        )


def fuzz_into(s: Stack, fuzz: dict[str, list[bytes]], sent: dict, rng: np.random.Generator) -> None:
    sess = s.probe.session
    # low priority and blocking: the payloads queue behind the real traffic, and none is lost
    pubs = {
        t: sess.declare_publisher(
            f"lago/{ROBOT}/{t}",
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.BACKGROUND,
            express=False,
        )
        for t in TOPICS
    }
    captured: dict[str, list[bytes]] = {t: [] for t in TOPICS}
    lock = threading.Lock()
    own = set()

    def capture(topic):
        def f(sample):
            b = bytes(sample.payload.to_bytes())
            if b in own:
                return
            try:
                m = decode(b, TOPICS[topic])
            except Exception:
                return
            if m.robot_id == ROBOT and m.stamp_ns < 10**15:
                with lock:
                    captured[topic].append(b)

        return f

    subs = [sess.declare_subscriber(f"lago/{ROBOT}/{t}", capture(t)) for t in TOPICS]
    try:
        n_inv = min(len(v) for v in fuzz.values())
        batches = 100
        per = int(np.ceil(n_inv / batches))
        replay_every = max(1, batches // (REPLAYS // 3))
        for b in range(batches):
            for topic, payloads in fuzz.items():
                for p in payloads[b * per : (b + 1) * per]:
                    pubs[topic].put(p)
                    sent[topic]["invalid"] += 1
            for topic in TOPICS:
                k = REPLAYS - sent[topic]["replay"]
                if k <= 0:
                    continue
                with lock:
                    cap = list(captured[topic])
                if not cap:
                    continue
                # a few replays per batch, spread over the run: newest duplicated, old ones re-sent,
                # and copies with a different sequence number but the original stamp
                for _ in range(min(k, 3 if b % replay_every == 0 or b > batches - 5 else 0) if b < batches - 1 else k):
                    r = rng.random()
                    if r < 0.34:
                        p = cap[-1]
                    elif r < 0.67:
                        p = cap[int(rng.integers(len(cap)))]
                    else:
                        m = decode(cap[int(rng.integers(len(cap)))], TOPICS[topic])
                        p = encode(m, robot_id=m.robot_id, seq=int(rng.integers(0, 2**31)), stamp_ns=m.stamp_ns)
                    own.add(p)
                    pubs[topic].put(p)
                    sent[topic]["replay"] += 1
            time.sleep(0.03)
    finally:
        # the publishers stay declared until the probe closes: undeclaring one right after a burst
        # can discard what is still batched in it
        for x in subs:
            x.undeclare()
    for topic in TOPICS:
        assert sent[topic]["invalid"] + sent[topic]["replay"] >= PER_TOPIC, (topic, sent[topic])


def check_counts(s: Stack, sent: dict) -> None:
    rec = s.rec

    def counters(n):
        t = rec.last_telemetry(n)
        return t.counters if t else {}

    want = {}
    for topic, receivers in RECEIVERS.items():
        for n in receivers:
            want[(n, f"rejected/{topic}")] = sent[topic]["invalid"]
            want[(n, f"stale/{topic}")] = sent[topic]["replay"]

    def got():
        return {k: counters(k[0]).get(k[1], 0) for k in want}

    # the last telemetry of robot_sim is published before it exits, the others' keep coming
    wait_until(lambda: got() == want, 10, 0.1)
    g = got()
    assert g == want, {f"{n}:{k}": (g[(n, k)], v) for (n, k), v in want.items() if g[(n, k)] != v}
    # no replayed chunk reached the executor as a fresh answer, and none was lost from a full queue
    rs = counters("robot_sim")
    print(
        "counted:",
        {f"{n}:{k}": v for (n, k), v in sorted(got().items())},
        {k: v for k, v in rs.items() if k.startswith(("chunk_", "dropped"))},
    )
    assert rs.get("chunk_unknown", 0) == 0 and rs.get("chunk_invalid", 0) == 0, rs
    assert not any(k.startswith("dropped/") for c in map(counters, ("robot_sim", "planner", "refiner")) for k in c), rs


@pytest.mark.timeout(170)
def test_fuzzed_topics_change_nothing(tmp_path):
    t0 = time.monotonic()
    # the payloads are built while the clean episode runs (this process only waits meanwhile)
    box: list = []
    gen = threading.Thread(target=lambda: box.append((build_invalid(seed=1234), time.monotonic() - t0)), daemon=True)
    gen.start()
    end_clean, log_clean, tel_clean = run_episode(tmp_path, "clean", None)
    gen.join(120)
    assert box, "payload generation failed or hung"
    fuzz, t_gen = box[0]
    end_fuzz, log_fuzz, tel_fuzz = run_episode(tmp_path, "fuzzed", fuzz)
    print(
        f"generated {sum(len(v) for v in fuzz.values())} invalid payloads in {t_gen:.1f} s (during the clean run); "
        f"outcome clean {end_clean['outcome']} fuzzed {end_fuzz['outcome']}; total {time.monotonic() - t0:.1f} s"
    )
    assert end_fuzz["outcome"] == end_clean["outcome"]
    assert end_fuzz["steps"] == end_clean["steps"] and end_fuzz["chunks"] == end_clean["chunks"]
    for k in ("cmd", "step", "chunk", "flags", "request_id", "obs_step", "effect", "accepted"):
        a, b = getattr(log_fuzz, k), getattr(log_clean, k)
        assert a.shape == b.shape, k
        assert np.array_equal(a, b), k
    # a clean run rejects nothing
    assert not any(k.startswith(("rejected/", "stale/")) and v for c in tel_clean.values() for k, v in c.items()), (
        tel_clean
    )


def test_refiner_survives_a_refinement_beyond_the_wire_bounds():
    """A MINCO solution that overshoots the wire bound (|x| > 10) is passed through unrefined, flagged."""
    from common.config import StackConfig
    from services.refiner.server import RefinerService

    # retimed pieces (fixed_total) can overshoot far; with one step per piece these keypoints
    # stay inside the bound
    svc = RefinerService(StackConfig(), {"time_mode": "fixed_total"})
    acts = np.tile(np.r_[0.5, 0, 0.3, 1, 0, 0, 0, 1, 0, 0.5], (16, 1)).astype(np.float32)
    # rot6d keypoints anywhere up to the bound: the quintic between them overshoots to about -11
    acts[:, 3:9] = np.random.default_rng(0).uniform(-9.9, 9.9, (16, 6))
    chunk = M.PlannedChunk(
        request_id=1,
        episode=0,
        obs_step=0,
        actions=acts,
        goal=np.zeros(3, np.float32),
        variant="x",
        model_id="m",
        inference_ms=0.0,
        source="policy",
        trigger="free",
        plan_ms=0.0,
    )
    msg, outcome = svc.process(chunk, None)
    assert outcome in ("unsendable", "failed")
    assert msg.refine_failed and msg.trajectory is None
    np.testing.assert_array_equal(msg.samples, acts)


def test_order_filters_refuse_stale_duplicate_and_out_of_order_messages():
    """The filters the services put in front of their queues (no Zenoh needed)."""
    from common.transport import ChunkOrder, StampOrder

    def state(step, stamp, episode=0):
        return M.ExecState(
            episode=episode,
            step=step,
            ee_pos=np.zeros(3),
            ee_vel=np.zeros(3),
            ee_acc=np.zeros(3),
            gripper=0.5,
            committed_start_step=step,
            committed=np.zeros((0, 10), np.float32),
            active_chunk=-1,
            delta_last=-1,
            t_d=1,
            stamp_ns=stamp,
        )

    def chunk(rid, obs, stamp, episode=0):
        return M.PolicyChunk(
            request_id=rid,
            episode=episode,
            obs_step=obs,
            actions=np.zeros((16, 10), np.float32),
            goal=np.zeros(3, np.float32),
            variant="x",
            model_id="m",
            inference_ms=0.0,
            stamp_ns=stamp,
        )

    restarts = []
    states = StampOrder(on_accept=lambda prev, m: restarts.append(m.step) if prev and m.step < prev.step else None)
    assert states(state(5, 100)) and not states(state(5, 100)) and not states(state(4, 90))  # duplicate, stale
    assert states(state(6, 110))
    chunks = ChunkOrder(15, state=lambda: states.newest)
    assert chunks(chunk(3, 6, 1000))
    assert not chunks(chunk(3, 6, 1000))  # exact duplicate
    assert chunks(chunk(3, 6, 1500))  # the executor re-sent the request: a new answer passes
    assert not chunks(chunk(2, 1, 900))  # older request
    assert not chunks(chunk(3, 6, 1000))  # a copy of the first answer, after the second one
    assert chunks(chunk(4, 8, 2000))  # a newer request
    assert not chunks(chunk(3, 6, 1500))  # the re-answer, now out of order
    # older episode refused; a chunk that can no longer take effect (δ > 15) refused
    chunks2 = ChunkOrder(15, state=lambda: states.newest)
    assert chunks2(chunk(7, 2, 10, episode=1))
    assert not chunks2(chunk(8, 3, 20, episode=0))
    assert states(state(30, 200, episode=1))
    assert not chunks2(chunk(9, 14, 30, episode=1))  # 30 + 1 - 14 = 17 > 15
    assert chunks2(chunk(9, 16, 30, episode=1))
    # a restarted executor (newer stamps, steps begin again) is seen, and its ids accepted after reset()
    assert states(state(0, 300, episode=0)) and restarts == [0]
    chunks2.reset()
    assert chunks2(chunk(0, 0, 40, episode=0))
