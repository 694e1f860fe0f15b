"""Well-formed messages with hostile values, against the full stack (realtime clock).

``test_fuzz.py`` sends malformed payloads; this file sends messages that decode (or, for the
decoder's own bounds, fail by one field), built with the ``common.messages`` models and
``common.codec.encode`` with explicit ``stamp_ns`` and ``seq``, on the probe's Zenoh session:

1. ``test_hostile_values_and_poison_messages``
   (a) for every topic a service subscribes to (``policy/request``, ``chunk/policy``,
       ``chunk/planned``, ``chunk/exec``, ``exec/state``, ``scene``, ``control/clear_fault``;
       no service subscribes to ``episode``), one message per field and extreme value (ints at
       their bounds, floats at their bounds, arrays at their bounds and largest sizes, strings
       at their longest, stamps at 0, the maximum, now and now ± a lead), then random mixtures
       of them. The base of each is the live message (the newest request, state and scene, or a
       hold answer to the live request), so the extremes get past the order filters and into
       the planner, the refiner, inference and the executor;
   (b) single poison messages: the decoder's bounds (``trajectory.t0`` 1e300, ``effect_pva``
       1e3, a ±1000 m workspace, ids beyond int32), stamps and episodes at their maximum on each
       filtered topic, forged ids ahead of the executor, trajectories that start far from their
       chunk (refused by the executor), and the largest valid start state, workspace and scene.
       After each one the real stream must drive the robot again: the time until a chunk that
       answers a request issued after the message is executed is measured and bounded (and, as a
       control, measured once with nothing sent).
2. ``test_forged_answers_for_the_live_request``: the live ``policy/request`` is answered on
   ``chunk/exec`` and/or ``chunk/policy`` before the real answer, with wild but valid actions.
   Commands must stay in the workspace and within v_max per axis; the measured end effector
   must not stay away from its command (the following-error stop ends the episode ``aborted``).
   The largest distance of the measured end effector outside the workspace and its largest
   speed are measured from the episode logs.

Both assert that no service crashed or restarted, that nothing was dropped from a queue or
raised in a handler, and that each service's RSS grew by less than ``RSS_GROWTH_MB``. The
figures are printed (one line per hostile class) for ``reports/reliability.md``.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import types
import typing
from collections import Counter
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest
import zenoh
from annotated_types import Ge, Le, MaxLen, MinLen
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from common import messages as M
from common.arrays import ArraySpec
from common.codec import _ext_array, _ext_hook, decode, encode
from common.execution import FLAG_FAULT
from common.keys import topic_key
from tests.conftest import wait_until
from tests.reliability.stack import SERVICES, Stack
from tests.reliability.test_fuzz import RECEIVERS as FUZZ_RECEIVERS

ROBOT = "eval"
I32, I64 = M.INT_MAX, M.INT64_MAX
S = 10**9  # ns per second
LEAD_NS = int(0.9 * S)  # a stamp this far ahead is inside StampOrder's jitter allowance (1 s)
RSS_GROWTH_MB = 150.0
RSS_KILL_MB = 3000.0  # a service past this is killed at once (and the test fails): the machine is shared
#: a refused poison must leave the real stream driving the robot within this (one request cycle
#: is T_a - T_d <= 7 steps = 0.7 s, plus inference, planning and refinement on loaded cores)
RECOVERY_S = 3.0
#: a forged stamp inside the jitter allowance is accepted by design and shuts out the real stream
#: until the real stamps pass it (<= 0.9 s), which can cost one request (deadline 1.5 s)
RECOVERY_LEAD_S = 5.0

TYPES: dict[str, type[M.Message]] = {
    "control/clear_fault": M.ClearFault,
    "scene": M.Scene,
    "policy/request": M.PolicyRequest,
    "exec/state": M.ExecState,
    "chunk/exec": M.ExecChunk,
    "chunk/planned": M.PlannedChunk,
    "chunk/policy": M.PolicyChunk,
}
#: who subscribes to what (each counts its own refusals); nobody subscribes to ``episode``
RECEIVERS = {**FUZZ_RECEIVERS, "control/clear_fault": ["robot_sim"]}
HEADER = {"schema_version", "robot_id", "seq", "stamp_ns"}
R_DOWN6 = np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0])  # rot6d of the top-down grasp orientation


# =========================================================================== extreme values


def _unwrap(ann, meta: list) -> tuple[typing.Any, list, bool]:
    """(base annotation, constraints, optional) of a field annotation."""
    optional = False
    while True:
        origin = typing.get_origin(ann)
        if origin is typing.Annotated:
            base, *extra = typing.get_args(ann)
            for m in extra:
                meta = meta + (list(m.metadata) if isinstance(m, FieldInfo) else [m])
            ann = base
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(ann) if a is not type(None)]
            optional = optional or len(args) < len(typing.get_args(ann))
            assert len(args) == 1, ann
            ann = args[0]
        else:
            return ann, meta, optional


def _bound(meta: list, kind) -> typing.Any:
    for m in meta:
        if isinstance(m, kind):
            return getattr(m, {Ge: "ge", Le: "le", MaxLen: "max_length", MinLen: "min_length"}[kind])
    return None


def array_extremes(spec: ArraySpec, base: np.ndarray | None) -> list[tuple[str, np.ndarray]]:
    """Arrays at their bounds (all low, all high, alternating) and at their largest and smallest
    sizes, in the declared dtype."""
    dt = np.dtype(spec.dtype)
    if dt.kind == "u":
        lo = float(spec.lo if spec.lo is not None else 0)
        hi = float(spec.hi if spec.hi is not None else np.iinfo(dt).max)
    else:
        lo = spec.lo if spec.lo is not None else -1e6
        hi = spec.hi if spec.hi is not None else 1e6
    fixed = [n for n in spec.shape if n is not None]
    if base is not None:
        shape = tuple(base.shape)
    else:
        shape = tuple(16 if n is None and i == 0 else (4 if n is None else n) for i, n in enumerate(spec.shape))
    out = [("lo", np.full(shape, lo, dt)), ("hi", np.full(shape, hi, dt))]
    alt = np.where(np.indices(shape).sum(axis=0) % 2 == 0, lo, hi) if shape else np.array(hi)
    out.append(("alternating", alt.astype(dt)))
    free = [i for i, n in enumerate(spec.shape) if n is None]
    if free:
        big = list(shape)
        room = spec.max_elements // max(1, int(np.prod(fixed)) if fixed else 1)
        if len(free) == 1:
            big[free[0]] = room
        else:  # share the room: the first free axis 16 (observation rows), the rest square
            first = min(16, room)
            big[free[0]] = first
            rest = room // first
            side = int(rest ** (1.0 / (len(free) - 1)))
            for i in free[1:]:
                big[i] = side
        out.append(("max_size", np.full(big, hi, dt)))
        small = list(shape)
        small[free[0]] = 0
        out.append(("empty", np.zeros(small, dt)))
    return out


def field_extremes(cls: type[BaseModel], name: str, base_value) -> list[tuple[str, typing.Any]]:
    """(label, value) of the extremes of one field of ``cls``; nested models by their fields."""
    f = cls.model_fields[name]
    ann, meta, optional = _unwrap(f.annotation, list(f.metadata))
    out: list[tuple[str, typing.Any]] = []
    if optional:
        out.append(("none", None))
    spec = next((m for m in meta if isinstance(m, ArraySpec)), None)
    origin = typing.get_origin(ann)
    if spec is not None:
        out += array_extremes(spec, base_value if isinstance(base_value, np.ndarray) else None)
    elif ann is bool:
        out += [("false", False), ("true", True)]
    elif ann is int:
        vals = [v for v in (_bound(meta, Ge), 0, _bound(meta, Le)) if v is not None]
        out += [(f"{v}", v) for v in dict.fromkeys(vals)]
    elif ann is float:
        out += [(f"{v:g}", float(v)) for v in (_bound(meta, Ge), _bound(meta, Le)) if v is not None]
    elif ann is str:
        n_max, n_min = _bound(meta, MaxLen) or 4096, _bound(meta, MinLen) or 0
        out += [("shortest", "x" * n_min), ("longest", "x" * n_max), ("longest_utf8", "\u00e9" * n_max)]
    elif origin is typing.Literal:
        out += [(f"{v}", v) for v in typing.get_args(ann)]
    elif origin is list:
        (item,) = typing.get_args(ann)
        n = _bound(meta, MaxLen) or 64
        out.append(("empty", []))
        if item is M.Obstacle or _unwrap(item, [])[0] is M.Obstacle:
            out += obstacle_lists(n)
        else:
            _, imeta, _ = _unwrap(item, [])
            out += [("longest_min", [_bound(imeta, Ge)] * n), ("longest_max", [_bound(imeta, Le)] * n)]
    elif origin is dict:
        _, vt = typing.get_args(ann)
        n = _bound(meta, MaxLen) or 64
        vbase, vmeta, _ = _unwrap(vt, [])
        out.append(("empty", {}))
        vspec = next((m for m in vmeta if isinstance(m, ArraySpec)), None)
        if vspec is not None:  # images: the largest array under each of the longest names
            big = array_extremes(vspec, None)
            arr = next(a for lbl, a in big if lbl == "max_size")
            out.append(("largest", {f"cam{i}" + "x" * 60: arr for i in range(n)}))
        else:  # counters: every value at its maximum under long names (no bound on a key)
            out.append(("largest", {f"{i:04d}" + "k" * 4092: _bound(vmeta, Le) for i in range(n)}))
    elif isinstance(ann, type) and issubclass(ann, BaseModel):
        out += nested_extremes(ann, base_value)
    else:  # pragma: no cover - a new field type: the generator must learn it
        raise AssertionError(f"{cls.__name__}.{name}: no extremes for {ann!r}")
    return out


def hold_trajectory(t0: float, action: np.ndarray, pieces: int = 15) -> M.TrajectoryMsg:
    c = np.zeros((pieces, 10, 6))
    c[:, :, 0] = action
    return M.TrajectoryMsg(t0=float(t0), durations=np.ones(pieces), coeffs=c)


def nested_extremes(cls: type[BaseModel], base) -> list[tuple[str, typing.Any]]:
    """Each field of a nested model at its extremes, the rest from ``base`` (variants that the
    model's validators refuse are left out), plus whole-message extremes of a trajectory."""
    if base is None:
        base = hold_trajectory(0.0, np.r_[0.5, 0, 0.3, R_DOWN6, 1.0]) if cls is M.TrajectoryMsg else None
    if base is None:
        return []
    fields = {k: getattr(base, k) for k in cls.model_fields}
    out = []
    for k in cls.model_fields:
        for lbl, v in field_extremes(cls, k, fields[k]):
            try:
                out.append((f"{k}={lbl}", cls(**{**fields, k: v})))
            except ValidationError:
                pass
    if cls is M.TrajectoryMsg:
        for n, dur, c in ((256, 1e3, 1e6), (256, 1e-6, -1e6), (256, 1e-6, 0.0), (1, 1e3, 0.0)):
            out.append(
                (
                    f"{n}_pieces_of_{dur:g}_coeffs_{c:g}",
                    M.TrajectoryMsg(t0=base.t0, durations=np.full(n, dur), coeffs=np.full((n, 10, 6), c)),
                )
            )
    return out


def _unit_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def obstacle_lists(n: int) -> list[tuple[str, list]]:
    """The most and the largest obstacles a scene may carry, of every kind."""
    rng = np.random.default_rng(3)
    need = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}
    out = []
    for size, label in ((10.0, "largest"), (1e-4, "smallest")):
        obs = []
        q = _unit_quats(rng, n)
        for i in range(n):
            kind = list(need)[i % 4]
            pos = rng.choice([-10.0, 10.0, 0.5], size=3)
            obs.append(M.Obstacle(kind=kind, pos=pos, quat=q[i], size=np.full(need[kind], size)))
        out.append((f"{n}_{label}", obs))
    return out


def build(cls: type[M.Message], fields: dict) -> M.Message | None:
    """The message, or None where a validator refuses the combination (never sent)."""
    try:
        msg = cls(**fields)
    except ValidationError:
        return None
    decode(encode(msg, robot_id=ROBOT, seq=1, stamp_ns=1), cls)  # valid on the wire too
    return msg


def payload_fields(msg: BaseModel) -> dict:
    return {k: getattr(msg, k) for k in type(msg).model_fields if k not in HEADER}


def single_field_variants(cls: type[M.Message], base: M.Message) -> list[tuple[str, dict]]:
    """(label, field overrides): one field at one extreme each."""
    fields = payload_fields(base)
    out = []
    for k in fields:
        for lbl, v in field_extremes(cls, k, fields[k]):
            out.append((f"{k}={lbl}", {k: v}))
    return out


def mixed_variants(rng: np.random.Generator, singles: list[tuple[str, dict]], n: int) -> list[tuple[str, dict]]:
    """Random mixtures: each field at one of its extremes with probability 0.3."""
    by_field: dict[str, list[dict]] = {}
    for lbl, ov in singles:
        by_field.setdefault(lbl.split("=")[0], []).append(ov)
    out = []
    for i in range(n):
        ov: dict = {}
        for opts in by_field.values():
            if rng.random() < 0.3:
                ov.update(opts[int(rng.integers(len(opts)))])
        out.append((f"mix{i}", ov))
    return out


#: sent in this order: the last one is accepted on the stamp-ordered topics and holds the real
#: stream back until the real stamps pass it
STAMP_VARIANTS = [
    ("stamp_ns=0", lambda now: 0),
    ("stamp_ns=max", lambda now: I64),
    ("stamp_ns=now-10s", lambda now: max(now - 10 * S, 0)),
    ("stamp_ns=now", lambda now: now),
    ("stamp_ns=now+0.9s", lambda now: now + LEAD_NS),
]
SEQ_VARIANTS = [("seq=0", 0), ("seq=max", I64)]


# =========================================================================== the probe's side


def raw_payload(msg: M.Message, edit, **header) -> bytes:
    """``msg`` on the wire with ``edit(obj)`` applied to its decoded map: a field beyond a bound,
    as a hostile sender would write it (no model would build it)."""
    obj = msgpack.unpackb(encode(msg, **header), raw=False, ext_hook=_ext_hook)
    edit(obj)
    return msgpack.packb(
        obj,
        use_bin_type=True,
        default=lambda o: _ext_array(np.ascontiguousarray(o)) if isinstance(o, np.ndarray) else o,
    )


def rss_mb(pid: int | None) -> float:
    if pid is None:
        return float("nan")
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except FileNotFoundError:
        pass
    return float("nan")


class Attacker:
    """Publishes hostile messages on the probe's session and tells its own messages apart from
    the real stream (the probe receives both)."""

    def __init__(self, s: Stack):
        self.s = s
        sess = s.probe.session
        self.pubs = {
            t: sess.declare_publisher(topic_key(ROBOT, t), congestion_control=zenoh.CongestionControl.BLOCK)
            for t in TYPES
        }
        self.own: set[tuple[int, int]] = set()
        self._seq = 1 << 40
        self._lock = threading.Lock()
        self.requests: list[tuple[float, M.PolicyRequest]] = []
        self.scenes: list[tuple[float, M.Scene]] = []
        self._req_cond = threading.Condition()
        self.subs = [
            sess.declare_subscriber(topic_key(ROBOT, "policy/request"), self._on(M.PolicyRequest, self.requests)),
            sess.declare_subscriber(topic_key(ROBOT, "scene"), self._on(M.Scene, self.scenes)),
        ]
        self.sent: Counter = Counter()  # class -> messages
        self.rss_killed: list[tuple[str, float]] = []
        self._stop = threading.Event()
        self.rss_peak: dict[str, float] = {}
        self._guard = threading.Thread(target=self._rss_guard, daemon=True)
        self._guard.start()

    def close(self) -> None:
        self._stop.set()
        self._guard.join(2)
        for x in self.subs:
            x.undeclare()

    # ------------------------------------------------------------------ the real stream
    def _on(self, cls, lst):
        def f(sample):
            try:
                m = decode(bytes(sample.payload.to_bytes()), cls)
            except Exception:
                return
            if (m.seq, m.stamp_ns) in self.own or m.robot_id != ROBOT:
                return
            with self._req_cond:
                lst.append((time.monotonic(), m))
                self._req_cond.notify_all()

        return f

    def is_real(self, m: M.Message) -> bool:
        return (m.seq, m.stamp_ns) not in self.own

    def state(self) -> M.ExecState | None:
        with self.s.rec.lock:
            for _, m in reversed(self.s.rec.states):
                if self.is_real(m):
                    return m
        return None

    def real_states_since(self, t0: float) -> list[tuple[float, M.ExecState]]:
        return [(t, m) for t, m in self.s.rec.states_since(t0) if self.is_real(m)]

    def request(self) -> M.PolicyRequest | None:
        with self._req_cond:
            return self.requests[-1][1] if self.requests else None

    def scene(self) -> M.Scene | None:
        with self._req_cond:
            return self.scenes[-1][1] if self.scenes else None

    def next_request(self, timeout: float = 5.0) -> M.PolicyRequest | None:
        """The next real request issued from now on (returns as soon as it arrives)."""
        with self._req_cond:
            n = len(self.requests)
            if not self._req_cond.wait_for(lambda: len(self.requests) > n, timeout):
                return None
            return self.requests[-1][1]

    # ------------------------------------------------------------------ sending
    def put(self, cls_name: str, topic: str, msg: M.Message, stamp: int | None = None, seq: int | None = None) -> int:
        with self._lock:
            if seq is None:
                self._seq += 1
                seq = self._seq
            stamp = time.monotonic_ns() if stamp is None else stamp
            self.own.add((seq, stamp))
        self.pubs[topic].put(encode(msg, robot_id=ROBOT, seq=seq, stamp_ns=stamp))
        self.sent[cls_name] += 1
        return stamp

    def put_raw(self, cls_name: str, topic: str, payload: bytes) -> None:
        self.pubs[topic].put(payload)
        self.sent[cls_name] += 1

    # ------------------------------------------------------------------ guards and figures
    def _rss_guard(self) -> None:
        while not self._stop.wait(0.25):
            for n in SERVICES:
                pid = self.s.pid(n)
                mb = rss_mb(pid)
                if mb == mb:
                    self.rss_peak[n] = max(self.rss_peak.get(n, 0.0), mb)
                if mb > RSS_KILL_MB:  # never let one service take the shared machine down
                    self.rss_killed.append((n, mb))
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass

    def counters(self, service: str, after: float | None = None, timeout: float = 5.0) -> dict[str, int]:
        """The service's counters from telemetry that arrived after ``after`` (default: any)."""
        rec = self.s.rec
        if after is not None:
            wait_until(lambda: any(t > after for t, _ in rec.telemetry[service][-3:]), timeout, 0.05)
        t = rec.last_telemetry(service)
        return dict(t.counters) if t else {}

    def snapshot(self, after: float | None = None) -> dict[str, dict[str, int]]:
        return {n: self.counters(n, after) for n in SERVICES}


def delta(
    before: dict[str, dict[str, int]],
    after: dict[str, dict[str, int]],
    prefixes: tuple[str, ...] = (
        "stale/",
        "rejected/",
        "work_cap",
        "rejected_",
        "refine_",
        "chunk_",
        "process_errors",
        "handler_errors",
        "dropped/",
        "plan_failures",
        "driver_faults",
    ),
) -> dict[str, int]:
    out = {}
    for n in after:
        for k, v in after[n].items():
            d = v - before.get(n, {}).get(k, 0)
            if d and k.startswith(prefixes):
                out[f"{n}:{k}"] = d
    return out


#: counters the real stream moves as well, left out of the printed summaries
NOISE = ("chunk_queued", "refine_ok", "refine_bounds_violated", "plan_failures")


def shown(d: dict[str, int]) -> dict[str, int]:
    """Refusals by reason (the per-topic totals and the real stream's own counters left out)."""
    totals = {f"{kind}/{t}" for kind in ("stale", "rejected") for t in TYPES}
    return {k: v for k, v in sorted(d.items()) if not k.endswith(NOISE) and k.split(":", 1)[1] not in totals}


# =========================================================================== the live context


def hold_action(st: M.ExecState) -> np.ndarray:
    """A benign action: the executor's command now (its position, the committed orientation)."""
    a = np.r_[0.5, 0.0, 0.3, R_DOWN6, 1.0]
    if st.cmd_pos is not None:
        a[0:3] = st.cmd_pos
    else:
        a[0:3] = st.ee_pos
    if len(st.committed):
        a[3:10] = st.committed[0, 3:10]
    return a


def chunk_base(cls: type[M.PolicyChunk], req: M.PolicyRequest, st: M.ExecState) -> dict:
    """A hold answer to ``req`` as ``cls`` (payload fields)."""
    a = hold_action(st)
    acts = np.tile(a, (16, 1)).astype(np.float32)
    f = dict(
        request_id=req.request_id,
        episode=req.episode,
        obs_step=req.obs_step,
        actions=acts,
        goal=a[0:3].astype(np.float32),
        variant="forged",
        model_id="forged",
        inference_ms=0.0,
    )
    if issubclass(cls, M.PlannedChunk):
        f.update(source="policy", trigger="forged", plan_ms=0.0)
    if cls is M.ExecChunk:
        f.update(trajectory=hold_trajectory(req.obs_step, a), samples=acts, refine_ms=0.0)
    return f


def topic_base(topic: str, att: Attacker) -> dict:
    st, req, sc = att.state(), att.request(), att.scene()
    cls = TYPES[topic]
    if topic == "control/clear_fault":
        return dict(operator="probe", note="")
    if topic == "scene":
        return payload_fields(sc)
    if topic == "policy/request":
        return payload_fields(req)
    if topic == "exec/state":
        return payload_fields(st)
    return chunk_base(cls, req, st)


# =========================================================================== recovery


def live_rid(att: Attacker) -> int:
    """The newest request id issued, by the newest real state or request (the state may lag)."""
    st, req = att.state(), att.request()
    return max(st.last_request_id if st is not None else -1, req.request_id if req is not None else -1)


def recovery_time(att: Attacker, t_sent: float, rid0: int, timeout: float) -> float | None:
    """Seconds from ``t_sent`` until the robot is driven by a chunk that answers a request issued
    after it (request id > ``rid0``): the whole real pipeline worked again."""

    def found():
        for t, m in att.real_states_since(t_sent):
            if m.active_chunk > rid0:
                return t
        return None

    wait_until(lambda: found() is not None, timeout, 0.02)
    t = found()
    return None if t is None else t - t_sent


EXECUTOR_KEYS = (
    "rejected_horizon",
    "rejected_invalid",
    "rejected_unknown",
    "rejected_old",
    "rejected_duplicate",
    "following_error_stops",
    "driver_faults",
)


def executor_gain(att: Attacker, st_before: M.ExecState | None, t_sent: float) -> dict[str, int]:
    """Executor counters (``exec/state``; they restart each episode) gained since ``st_before``."""
    last: dict[int, dict[str, int]] = {}
    for _, m in att.real_states_since(t_sent):
        last[m.episode] = m.counters
    out: dict[str, int] = {}
    for key in EXECUTOR_KEYS:
        g = 0
        for ep, c in last.items():
            base = st_before.counters.get(key, 0) if st_before is not None and st_before.episode == ep else 0
            g += c.get(key, 0) - base
        if g:
            out[f"robot_sim:executor/{key}"] = g
    return out


def measure(
    att: Attacker, send: typing.Callable[[], None], timeout: float = 15.0
) -> tuple[float | None, dict[str, int]]:
    """Send, then wait until the real stream drives the robot again; (seconds, counter changes)."""
    before = att.snapshot()
    st_before = att.state()
    rid_before = live_rid(att)
    send()
    t_sent = time.monotonic()
    # a forged answer for the live request may drive the robot: only a later request counts
    rid0 = max(rid_before, live_rid(att))
    rec_s = recovery_time(att, t_sent, rid0, timeout)
    after = att.snapshot(after=t_sent + 0.05)
    d = delta(before, after)
    d.update(executor_gain(att, st_before, t_sent))
    return rec_s, d


@dataclass
class Case:
    cls: str  # the hostile class, as printed
    topic: str
    send: typing.Callable[[Attacker], None]
    expect: dict[str, int]  # "service:counter" -> at least this increase (exactly, with ``exact``)
    bound: float = RECOVERY_S
    exact: bool = False


def _chunk_for_live(cls, topic: str, **ov) -> typing.Callable[[Attacker], None]:
    def send(a: Attacker) -> None:
        req = a.next_request(5.0)
        assert req is not None, "no request"
        f = {**chunk_base(cls, req, a.state()), **{k: (v(req) if callable(v) else v) for k, v in ov.items()}}
        a.put(f"poison {topic} {','.join(ov)}", topic, cls(**f))

    return send


def _traj_case(att: Attacker, t0_of, durations=None) -> None:
    req = att.next_request(5.0)
    assert req is not None
    f = chunk_base(M.ExecChunk, req, att.state())
    tr = f["trajectory"]
    d = tr.durations if durations is None else durations
    c = np.zeros((len(d), 10, 6))
    c[:, :, 0] = hold_action(att.state())
    f["trajectory"] = M.TrajectoryMsg(t0=float(t0_of(req)), durations=d, coeffs=c)
    att.put("poison chunk/exec trajectory", "chunk/exec", M.ExecChunk(**f))


def poison_cases(att: Attacker) -> list[Case]:
    def with_header(topic, stamp_of=None, **ov):
        def send(a: Attacker) -> None:
            base = topic_base(topic, a)
            f = {**base, **{k: (v(base) if callable(v) else v) for k, v in ov.items()}}
            now = time.monotonic_ns()
            a.put(f"poison {topic}", topic, TYPES[topic](**f), stamp=None if stamp_of is None else stamp_of(now))

        return send

    def raw(topic, edit):
        def send(a: Attacker) -> None:
            base = topic_base(topic, a)
            a.put_raw(
                f"decoder {topic}",
                topic,
                raw_payload(TYPES[topic](**base), edit, robot_id=ROBOT, seq=1, stamp_ns=time.monotonic_ns()),
            )

        return send

    def set_(**kv):
        return lambda o: o.update(kv)

    def set_traj_t0(o):
        o["trajectory"]["t0"] = 1e300

    big_pva = np.full((3, 10), 1e3)
    # the decoder's bounds: refused by field, whatever the stream (one burst, counted exactly)
    decoder = [
        ("chunk/exec", set_traj_t0, ["robot_sim:rejected/chunk/exec/trajectory"]),
        ("chunk/policy", set_(effect_step=0, effect_pva=big_pva), ["planner:rejected/chunk/policy/effect_pva"]),
        ("chunk/planned", set_(effect_step=0, effect_pva=big_pva), ["refiner:rejected/chunk/planned/effect_pva"]),
        ("policy/request", set_(effect_step=0, effect_pva=big_pva), ["inference:rejected/policy/request/effect_pva"]),
        (
            "scene",
            set_(workspace_lo=np.full(3, -1000.0), workspace_hi=np.full(3, 1000.0)),
            ["planner:rejected/scene/workspace_lo"],
        ),
        ("chunk/policy", set_(episode=2**64 - 1), ["planner:rejected/chunk/policy/episode"]),
        ("chunk/exec", set_(request_id=2**31), ["robot_sim:rejected/chunk/exec/request_id"]),
        ("exec/state", set_(step=2**31), ["planner:rejected/exec/state/step", "refiner:rejected/exec/state/step"]),
        (
            "exec/state",
            set_(stamp_ns=2**63),
            ["planner:rejected/exec/state/stamp_ns", "refiner:rejected/exec/state/stamp_ns"],
        ),
        ("control/clear_fault", set_(operator=""), ["robot_sim:rejected/control/clear_fault/operator"]),
    ]
    want: Counter = Counter()
    for _, _, keys in decoder:
        want.update(keys)

    def send_decoder(a: Attacker) -> None:
        for topic, edit, _ in decoder:
            raw(topic, edit)(a)

    cases = [
        # the same measurement with nothing sent: what one request cycle takes here
        Case("control: nothing sent", "-", lambda a: None, {}),
        Case(
            "decoder bounds (t0 1e300, effect_pva 1e3, workspace ±1000 m, ids beyond int32, stamp 2^63)",
            "all",
            send_decoder,
            dict(want),
            exact=True,
        ),
    ]
    # stamps and episodes at their maximum on every filtered topic
    for topic in ("policy/request", "exec/state", "scene"):
        who = RECEIVERS[topic]
        cases.append(
            Case(
                f"stamp max: {topic}",
                topic,
                with_header(topic, stamp_of=lambda now: I64),
                {f"{n}:stale/{topic}/stamp_ahead": 1 for n in who},
            )
        )
        if topic != "scene":
            cases.append(
                Case(
                    f"episode max: {topic}",
                    topic,
                    with_header(topic, episode=I32),
                    {f"{n}:stale/{topic}/episode_ahead": 1 for n in who},
                )
            )
    cases.append(Case("step max: exec/state", "exec/state", with_header("exec/state", step=I32), {}))
    cases.append(
        Case("last_request_id max: exec/state", "exec/state", with_header("exec/state", last_request_id=I32), {})
    )
    # forged ids on every chunk topic: refused against the receiver's view of exec/state
    for topic, cls in (("chunk/policy", M.PolicyChunk), ("chunk/planned", M.PlannedChunk), ("chunk/exec", M.ExecChunk)):
        (who,) = RECEIVERS[topic]
        for fld, reason in (("episode", "episode_ahead"), ("request_id", "id_ahead"), ("obs_step", "step_ahead")):
            cases.append(
                Case(
                    f"{fld} max: {topic}",
                    topic,
                    _chunk_for_live(cls, topic, **{fld: I32}),
                    {f"{who}:stale/{topic}/{reason}": 1},
                )
            )
        # within the filter's slack (the next episode): it gets in, and must be forgotten
        cases.append(
            Case(f"episode +1: {topic}", topic, _chunk_for_live(cls, topic, episode=lambda r: r.episode + 1), {})
        )
    # trajectories that pass the decoder and must be refused by the executor: ``invalid`` to
    # robot_sim, ``rejected_horizon`` in the executor's counters (seen in exec/state unless the
    # episode ended before the next state)
    T_p = att.s.cfg.timing.T_p
    HORIZON = {"robot_sim:chunk_invalid": 1, "robot_sim:executor/rejected_horizon": 1}
    cases += [
        Case("executor: t0 = 2^31-1", "chunk/exec", lambda a: _traj_case(a, lambda r: float(I32)), HORIZON),
        Case(
            "executor: t0 = obs_step + 200",
            "chunk/exec",
            lambda a: _traj_case(a, lambda r: r.obs_step + 200.0),
            HORIZON,
        ),
        Case(
            "executor: t0 = obs_step + T_p + 1",
            "chunk/exec",
            lambda a: _traj_case(a, lambda r: r.obs_step + T_p + 1.0),
            HORIZON,
        ),
        Case(
            "executor: 1000 steps long",
            "chunk/exec",
            lambda a: _traj_case(a, lambda r: float(r.obs_step), durations=np.full(1, 1e3)),
            HORIZON,
        ),
    ]
    # the largest valid start state, workspace and scene
    pva = np.where(np.indices((3, 10)).sum(axis=0) % 2 == 0, -10.0, 10.0)
    cases += [
        Case(
            "largest valid: effect_pva ±10",
            "chunk/policy",
            _chunk_for_live(M.PolicyChunk, "chunk/policy", effect_step=lambda r: r.obs_step + 1, effect_pva=pva),
            {},
        ),
        Case(
            "largest valid: effect_pva ±10",
            "chunk/planned",
            _chunk_for_live(M.PlannedChunk, "chunk/planned", effect_step=lambda r: r.obs_step + 1, effect_pva=pva),
            {},
        ),
        Case(
            "largest valid: effect_pva ±10",
            "policy/request",
            with_header("policy/request", effect_step=lambda b: b["obs_step"] + 1, effect_pva=pva),
            {},
        ),
        Case(
            "largest valid: workspace ±10 m",
            "scene",
            with_header("scene", scene_id=I32 - 1, workspace_lo=np.full(3, -10.0), workspace_hi=np.full(3, 10.0)),
            {},
        ),
        Case(
            "largest valid: 64 obstacles of size 10",
            "scene",
            with_header(
                "scene",
                scene_id=I32 - 2,
                obstacles=obstacle_lists(64)[0][1],
                workspace_lo=np.full(3, -10.0),
                workspace_hi=np.full(3, 10.0),
            ),
            {},
        ),
        # inside the jitter allowance: accepted by design, the real stream waits until it passes
        Case(
            "stamp now+0.9 s: policy/request",
            "policy/request",
            with_header("policy/request", stamp_of=lambda now: now + LEAD_NS),
            {},
            RECOVERY_LEAD_S,
        ),
        Case(
            "stamp now+0.9 s, step max: exec/state",
            "exec/state",
            with_header("exec/state", stamp_of=lambda now: now + LEAD_NS, step=I32),
            {},
            RECOVERY_LEAD_S,
        ),
        Case(
            "stamp now+0.9 s: scene",
            "scene",
            with_header("scene", stamp_of=lambda now: now + LEAD_NS),
            {},
            RECOVERY_LEAD_S,
        ),
    ]
    return cases


# =========================================================================== the tests


def start(s: Stack) -> tuple[Attacker, dict[str, int], dict[str, float]]:
    assert wait_until(lambda: s.rec.accepted() >= 2, 120, 0.05), "the pipeline did not start:\n" + s.log_text()[-3000:]
    att = Attacker(s)
    assert wait_until(lambda: None not in (att.request(), att.scene(), att.state()), 10, 0.02)
    assert wait_until(lambda: all(s.rec.last_telemetry(n) for n in SERVICES), 10, 0.05)
    pids = {n: s.pid(n) for n in SERVICES}
    rss0 = {n: rss_mb(pids[n]) for n in SERVICES}
    return att, pids, rss0


def check_alive(s: Stack, att: Attacker, pids: dict[str, int], rss0: dict[str, float]) -> dict[str, float]:
    assert not att.rss_killed, f"killed for memory: {att.rss_killed}"
    for n, pid in pids.items():
        assert s.pid(n) == pid, f"{n} died or was restarted:\n" + s.log_text()[-4000:]
    restarts = {c.spec.name: c.restarts for c in s.launcher.children}
    assert all(v == 0 for v in restarts.values()), restarts
    growth = {n: rss_mb(pids[n]) - rss0[n] for n in SERVICES}
    print(
        "RSS MB (start -> end, growth; peak): "
        + ", ".join(
            f"{n} {rss0[n]:.0f} -> {rss0[n] + growth[n]:.0f} ({growth[n]:+.1f}; {att.rss_peak.get(n, float('nan')):.0f})"
            for n in SERVICES
        )
    )
    for n, g in growth.items():
        assert g < RSS_GROWTH_MB, (n, g)
    return growth


def check_no_errors(att: Attacker) -> None:
    bad = {
        f"{n}:{k}": v
        for n in SERVICES
        for k, v in att.counters(n).items()
        if k.startswith(("handler_errors", "process_errors", "dropped/", "counters/overflow")) and v
    }
    assert not bad, bad


def send_extremes(att: Attacker, topic: str, rng: np.random.Generator, n_mixed: int) -> tuple[int, int]:
    """Every single-field extreme, then ``n_mixed`` mixtures, on ``topic``; returns (sent, left
    out because a validator refuses the combination)."""
    cls = TYPES[topic]
    base = cls(**topic_base(topic, att))
    variants = single_field_variants(cls, base)
    fields = {lbl.split("=")[0] for lbl, _ in variants}
    missing = set(payload_fields(base)) - fields
    assert not missing, f"{topic}: fields without extremes: {missing}"
    variants += mixed_variants(rng, variants, n_mixed)
    name = f"extremes {topic}"
    sent = skipped = 0
    chunk = topic.startswith("chunk/")
    group = 0
    for lbl, ov in variants:
        if chunk and group == 0:
            att.next_request(3.0)  # a fresh live request: the answers below are for it
        f = {**topic_base(topic, att), **ov}
        msg = build(cls, f)
        if msg is None:
            skipped += 1
            continue
        att.put(name, topic, msg)
        sent += 1
        group = (group + 1) % 6
        # robot_sim takes one ClearFault per loop turn (<= 0.2 s) from a queue of 4: paced, none is dropped
        time.sleep(0.06 if chunk else 0.22 if topic == "control/clear_fault" else 0.015)
    # the header: stamps at 0, max, past and now; sequence numbers at 0 and max
    now_base = cls(**topic_base(topic, att))
    pause = 0.22 if topic == "control/clear_fault" else 0.015
    for lbl, seq in SEQ_VARIANTS:
        att.put(name, topic, now_base, seq=seq)
        sent += 1
        time.sleep(pause)
    for lbl, stamp_of in STAMP_VARIANTS:
        att.put(name, topic, now_base, stamp=stamp_of(time.monotonic_ns()))
        sent += 1
        time.sleep(pause)
    return sent, skipped


@pytest.mark.timeout(240)
def test_hostile_values_and_poison_messages(tmp_path):
    t_start = time.monotonic()
    # no obstacles: a policy pressing against one trips the following-error stop in a clean run
    # too, and every stop here must come from a hostile message
    with Stack(tmp_path, clock="realtime", episodes=0, seed=1000, name="hostile", stop_with_robot=False) as s:
        att, pids, rss0 = start(s)
        rng = np.random.default_rng(11)
        summary: list[str] = []
        try:
            # (a) extremes of every field on every topic a service subscribes to
            for topic in TYPES:
                box = {}
                t0 = time.monotonic()
                n_mixed = 4 if topic == "control/clear_fault" else 12
                rec_s, d = measure(att, lambda: box.update(r=send_extremes(att, topic, rng, n_mixed)))
                sent, skipped = box["r"]
                summary.append(
                    f"extremes {topic}: sent {sent} (left out {skipped}: refused by a model validator) in "
                    f"{time.monotonic() - t0:.1f} s; real stream driving again "
                    f"{rec_s if rec_s is None else round(rec_s, 2)} s after; {shown(d)}"
                )
                print(summary[-1])
                assert rec_s is not None and rec_s <= RECOVERY_LEAD_S, summary[-1]
            # (b) poison messages, one at a time
            worst: dict[str, float] = {}
            for case in poison_cases(att):
                assert wait_until(lambda: att.state().active_chunk >= 0, 15, 0.02), "no chunk drives the robot"
                ep_before = att.state().episode
                n0 = sum(att.sent.values())
                rec_s, d = measure(att, lambda: case.send(att))
                summary.append(
                    f"{case.cls} [{case.topic}]: sent {sum(att.sent.values()) - n0}, real stream driving "
                    f"again after {rec_s if rec_s is None else round(rec_s, 2)} s; {shown(d)}"
                )
                print(summary[-1])
                assert rec_s is not None and rec_s <= case.bound, summary[-1]
                for k, n in case.expect.items():
                    if k == "robot_sim:executor/rejected_horizon" and att.state().episode != ep_before:
                        continue  # the episode ended: its counters after the refusal were never published
                    assert (d.get(k, 0) == n) if case.exact else (d.get(k, 0) >= n), (case.cls, k, n, d)
                key = case.cls.split(":")[0]
                worst[key] = max(worst.get(key, 0.0), rec_s)
            print("worst recovery by class:", {k: round(v, 2) for k, v in worst.items()})
            # the stream goes on
            # (the executor's counters restart with each episode)
            st0 = att.state()
            acc = st0.counters.get("chunks_accepted", 0)

            def accepted_more() -> bool:
                st = att.state()
                n = st.counters.get("chunks_accepted", 0)
                return n > acc + 1 if st.episode == st0.episode else n > 1

            assert wait_until(accepted_more, 10, 0.05), "no chunk accepted after the poison"
            check_no_errors(att)
            check_alive(s, att, pids, rss0)
            ep_last = att.state().episode
            s.stop()
            assert wait_until(lambda: not s.alive("robot_sim"), 30, 0.1)
        finally:
            att.close()
        stops = [m for t, m in s.rec.episodes if m.event == "end" and m.reason and "following error" in m.reason]
        figs = check_episode_logs(s, range(ep_last + 1))
    print("sent:", dict(att.sent), "in all", sum(att.sent.values()))
    print(f"following-error stops: {len(stops)}, episodes aborted by them: {[m.episode for m in stops]}")
    print_figures("hostile values", figs)
    print(f"total {time.monotonic() - t_start:.1f} s")
    check_following(s, figs)


# --------------------------------------------------------------------------- forged answers


def wild_actions(rng: np.random.Generator) -> np.ndarray:
    a = np.empty((16, 10), np.float32)
    a[:, 0:3] = rng.uniform(-10.0, 10.0, (16, 3))
    a[:, 3:9] = np.clip(rng.normal(0.0, 1.0, (16, 6)), -10, 10)
    a[:, 9] = rng.integers(0, 2, 16)
    return a


def forge(att: Attacker, rng: np.random.Generator, mode: str, req: M.PolicyRequest) -> None:
    acts = wild_actions(rng)
    base = dict(
        request_id=req.request_id,
        episode=req.episode,
        obs_step=req.obs_step,
        actions=acts,
        goal=np.clip(acts[-1, 0:3], -10, 10),
        variant="forged",
        model_id="forged",
        inference_ms=0.0,
    )
    if mode in ("exec", "exec_traj", "both"):
        traj = None
        if mode == "exec_traj":  # a piecewise-linear trajectory through the wild keypoints
            c = np.zeros((15, 10, 6))
            c[:, :, 0] = acts[:-1]
            c[:, :, 1] = np.diff(acts.astype(np.float64), axis=0)
            traj = M.TrajectoryMsg(t0=float(req.obs_step), durations=np.ones(15), coeffs=c)
        att.put(
            "forged answers",
            "chunk/exec",
            M.ExecChunk(
                **base, source="policy", trigger="forged", plan_ms=0.0, trajectory=traj, samples=acts, refine_ms=0.0
            ),
        )
    if mode in ("policy", "both"):
        att.put("forged answers", "chunk/policy", M.PolicyChunk(**base))


def episode_figures(log: dict, lo: np.ndarray, hi: np.ndarray) -> dict[str, float]:
    t, cmd, ee, flags = log.t, log.cmd, log.ee_pos, log.flags
    meas = (flags & FLAG_FAULT) == 0  # stop ticks repeat the last measurement
    e = ee[meas]
    out_d = np.linalg.norm(np.maximum(lo - e, 0.0) + np.maximum(e - hi, 0.0), axis=1) if len(e) else np.zeros(1)
    tm = t[meas]
    speed = 0.0
    if len(e) > 1:
        dt = np.diff(tm)
        ok = dt > 1e-4
        speed = float(np.max(np.linalg.norm(np.diff(e, axis=0)[ok], axis=1) / dt[ok])) if ok.any() else 0.0
    # following error: the measurement at tick k against the command of tick k - 1
    err = np.linalg.norm(ee[1:] - cmd[:-1, 0:3], axis=1)
    err = np.where(meas[1:], err, 0.0)
    return {
        "outside_m": float(out_d.max()),
        "ee_speed": speed,
        "follow_err_max": float(err.max()) if len(err) else 0.0,
        "ticks": float(len(t)),
        "fault": float(bool((flags & FLAG_FAULT).any())),
    }


def longest_over(log: dict, bound: float) -> float:
    """Longest stretch (s) of measured ticks with the end effector more than ``bound`` from the
    previous command."""
    t, cmd, ee, flags = log.t, log.cmd, log.ee_pos, log.flags
    meas = (flags & FLAG_FAULT) == 0
    longest, since = 0.0, None
    for k in range(1, len(t)):
        over = meas[k] and np.linalg.norm(ee[k] - cmd[k - 1, 0:3]) > bound
        if over:
            since = t[k] if since is None else since
            longest = max(longest, t[k] - since)
        else:
            since = None
    return longest


def check_episode_logs(s: Stack, episodes: typing.Iterable[int]) -> list[dict[str, float]]:
    """Every command of the episodes inside the workspace, per axis within v_max over the time
    between commands, gripper in [0, 1]; the measured end effector's figures per episode."""
    lim = s.cfg.limits
    lo, hi, v_max = np.asarray(lim.workspace_lo), np.asarray(lim.workspace_hi), float(lim.v_max)
    figs = []
    for ep in episodes:
        if not (s.log_dir / f"episode_{ep:04d}.npz").exists():
            continue
        log = s.episode_log(ep)
        cmd, t = log.cmd, log.t
        if len(t) < 2:
            continue
        assert np.isfinite(cmd).all(), ep
        assert np.all(cmd[:, 0:3] >= lo - 1e-9) and np.all(cmd[:, 0:3] <= hi + 1e-9), ep
        dt = np.diff(t)
        assert np.all(dt > 0), ep
        dp = np.abs(np.diff(cmd[:, 0:3], axis=0))
        assert np.all(dp <= v_max * dt[:, None] + 1e-6), (ep, float(np.max(dp / dt[:, None])))
        assert (cmd[:, 9] >= 0).all() and (cmd[:, 9] <= 1).all(), ep
        f = episode_figures(log, lo, hi)
        f["episode"] = ep
        f["cmd_axis_speed"] = float(np.max(dp / dt[:, None]))
        f["longest_over_s"] = longest_over(log, lim.following_error_m)
        figs.append(f)
    assert figs, "no episode log"
    return figs


def check_following(s: Stack, figs: list[dict[str, float]]) -> None:
    """The measured end effector never stayed away from its command: the stop fired first (the
    check runs when a tick reads the state; the log stamps the command a little later). And it
    stayed inside the workspace (within 1 mm): the commands keep ``face_margin`` inside the box,
    and the tilt cone keeps a forged orientation from swinging the wrist into the table, which
    pushed the hand out by up to 1.1 cm (reports/reliability.md)."""
    lim = s.cfg.limits
    assert max(f["longest_over_s"] for f in figs) < lim.following_error_s + 0.02, figs
    assert max(f["outside_m"] for f in figs) <= 1e-3, figs


def print_figures(label: str, figs: list[dict[str, float]]) -> None:
    for f in figs:
        print(
            "  episode {episode}: {ticks:.0f} ticks, stopped by a fault {fault:.0f}, EE outside the box "
            "{outside_m:.3f} m, EE speed {ee_speed:.2f} m/s, largest following error {follow_err_max:.3f} m "
            "(longest over the bound {longest_over_s:.3f} s), command speed per axis "
            "{cmd_axis_speed:.3f} m/s".format(**f)
        )
    print(
        f"{label}: largest EE distance outside the workspace {max(f['outside_m'] for f in figs):.3f} m, largest EE "
        f"speed {max(f['ee_speed'] for f in figs):.2f} m/s, largest command speed per axis "
        f"{max(f['cmd_axis_speed'] for f in figs):.3f} m/s, longest stretch over the following-error bound "
        f"{max(f['longest_over_s'] for f in figs):.3f} s ({len(figs)} episodes)"
    )


@pytest.mark.timeout(200)
def test_forged_answers_for_the_live_request(tmp_path):
    t_start = time.monotonic()
    with Stack(tmp_path, clock="realtime", episodes=0, seed=1000, name="forged", stop_with_robot=False) as s:
        att, pids, rss0 = start(s)
        rng = np.random.default_rng(5)
        modes = ["exec", "exec_traj", "policy", "both"]
        forged: Counter = Counter()
        try:
            before = att.snapshot()
            t_f0 = time.monotonic()
            ep0 = att.state().episode
            k = 0
            while time.monotonic() - t_f0 < 30.0:
                req = att.next_request(3.0)
                if req is None:
                    continue
                mode = modes[k % len(modes)]
                forge(att, rng, mode, req)
                forged[mode] += 1
                k += 1
            t_f1 = time.monotonic()
            # the real stream drives the robot again once nothing is forged
            rec_s = recovery_time(att, t_f1, live_rid(att), 15.0)
            after = att.snapshot(after=time.monotonic() + 0.1)
            d = delta(before, after)
            ends = [m for t, m in s.rec.episodes if m.event == "end" and t >= t_f0]
            check_no_errors(att)
            check_alive(s, att, pids, rss0)
            ep_last = att.state().episode
            s.stop()
            assert wait_until(lambda: not s.alive("robot_sim"), 30, 0.1)
        finally:
            att.close()
        figs = check_episode_logs(s, range(ep0, ep_last + 1))
        outcomes = Counter(m.outcome for m in ends)
        stops = [m for m in ends if m.reason and "following error" in m.reason]
    print(
        f"forged answers: {sum(forged.values())} requests answered ({dict(forged)}), "
        f"{att.sent['forged answers']} messages, outcomes {dict(outcomes)}, following-error stops {len(stops)}; "
        f"real stream driving again {rec_s if rec_s is None else round(rec_s, 2)} s after the last; {shown(d)}"
    )
    print_figures("forged answers", figs)
    print(f"total {time.monotonic() - t_start:.1f} s")
    assert sum(forged.values()) >= 10
    assert rec_s is not None and rec_s <= RECOVERY_S
    check_following(s, figs)
    # the tilt cone keeps a forged orientation from swinging the wrist into the table, so the arm
    # may follow every forged command; where it does not, the stop ends the episode
    assert all(m.outcome == "aborted" for m in stops)
