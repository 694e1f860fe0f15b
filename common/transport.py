"""Zenoh transport: sessions from config, typed pub/sub, an asyncio bridge, liveliness.

Threading rules (notes/zenoh.md §1, §4): Zenoh calls a subscriber callback on its own thread. The
callback here only decodes (pure Python, no Zenoh call, nothing blocking) and hands the message
over with ``loop.call_soon_threadsafe``; services do their work on their event loop. A payload
that fails to decode is counted and logged with its key expression, and never raises.

Never ``fork`` a process that holds a session: start children with ``spawn`` (or exec).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import queue
import threading
import time
from typing import Any, Callable, Generic, TypeVar

import zenoh

from common.codec import DecodeError, decode, encode
from common.config import StackConfig, ZenohConfig
from common.keys import alive_key, topic_key
from common.messages import Message

log = logging.getLogger("lago.transport")
M = TypeVar("M", bound=Message)

__all__ = [
    "Transport",
    "TypedPublisher",
    "ThreadedPublisher",
    "AsyncSubscription",
    "StampOrder",
    "ChunkOrder",
    "Refusal",
    "zenoh_config",
    "open_session",
]


def zenoh_config(
    zc: ZenohConfig, *, mode: str | None = None, listen: list[str] | None = None, connect: list[str] | None = None
) -> zenoh.Config:
    """Build a ``zenoh.Config`` from our typed settings (file first, then keys, then extras)."""
    conf = zenoh.Config.from_file(zc.config_file) if zc.config_file else zenoh.Config()
    mode = mode or zc.mode
    conf.insert_json5("mode", json.dumps(mode))
    endpoints = zc.connect if connect is None else connect
    if endpoints:
        conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    if mode == "client":
        # keep trying while the router comes up (or restarts) instead of failing at once
        conf.insert_json5("connect/timeout_ms", json.dumps(-1))
    lst = zc.listen if listen is None else listen
    if lst:
        conf.insert_json5("listen/endpoints", json.dumps(lst))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    for k, v in zc.tls.model_dump(exclude_none=True).items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    for k, v in zc.usrpwd.model_dump(exclude_none=True).items():
        conf.insert_json5(f"transport/auth/usrpwd/{k}", json.dumps(v))
    for k, v in zc.extra.items():
        conf.insert_json5(k, json.dumps(v))
    return conf


def open_session(zc: ZenohConfig, **kw: Any) -> zenoh.Session:
    return zenoh.open(zenoh_config(zc, **kw))


class Counters:
    """Thread-safe named counters (the Zenoh callback thread and the loop both write).

    At most ``max_names`` distinct names: counters are keyed by topic and reason, and no stream
    of messages may grow a service's telemetry without bound; increments of further names are
    counted as ``counters/overflow``.
    """

    def __init__(self, max_names: int = 512) -> None:
        self._lock = threading.Lock()
        self._c: collections.Counter[str] = collections.Counter()
        self._max = int(max_names)

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name not in self._c and len(self._c) >= self._max:
                name = "counters/overflow"
            self._c[name] += n

    def get(self, name: str) -> int:
        with self._lock:
            return self._c[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


class Refusal:
    """What an ``accept`` filter returns to refuse a message: falsy, with a short reason that the
    transport counts as ``stale/<topic>/<reason>`` (a bounded set per filter)."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason

    def __bool__(self) -> bool:
        return False

    def __repr__(self) -> str:
        return f"Refusal({self.reason!r})"


_OLD, _DUPLICATE, _AHEAD = Refusal("old"), Refusal("duplicate"), Refusal("stamp_ahead")
_EPISODE_AHEAD, _STEP_AHEAD, _ID_AHEAD, _LATE = (
    Refusal("episode_ahead"),
    Refusal("step_ahead"),
    Refusal("id_ahead"),
    Refusal("late"),
)


class StampOrder:
    """``accept`` filter for a topic with one publishing process per robot (``exec/state``,
    ``policy/request``, ``scene``: the executor's host): a message whose sender stamp is not newer
    than the newest accepted one is a duplicate or arrived out of order, and is refused.

    Stamps are the sender's monotonic clock, so a restarted publisher on the same host still
    stamps later than its predecessor. No single message can stop the stream:

    - a stamp that runs ahead of the newest accepted one by more than the time that has passed
      here (plus ``max_lead_s`` of transport jitter) is refused (``stamp_ahead``): a sender's clock
      cannot advance faster than ours, whatever host it is on. So is an ``episode`` more than one
      ahead of the newest (``episode_ahead``; episodes may go back: a new executor process);
    - refused messages that form a stream of their own (each stamped later than the one before
      by about the time that passed here, ``resync_n`` of them over ``resync_s``) mean the newest
      accepted message was not the real stream's (a forged first message, a rebooted sender
      host): the filter resynchronises on that stream (``resyncs`` counts it). Replays of old
      messages do not form such a stream.

    ``on_accept(previous, msg)`` runs for each accepted message (``previous`` is None for the
    first), under the filter's lock. ``clock`` returns ns (tests pass a stepped one).
    """

    def __init__(
        self,
        on_accept: Callable[[Any, Any], None] | None = None,
        *,
        max_lead_s: float = 1.0,
        resync_s: float = 0.5,
        resync_n: int = 3,
        clock: Callable[[], int] = time.monotonic_ns,
    ):
        self._lock = threading.Lock()
        self.newest: Any = None
        self._on_accept = on_accept
        self._lead_ns = int(max_lead_s * 1e9)
        self._resync_ns = int(resync_s * 1e9)
        self._resync_n = int(resync_n)
        self._clock = clock
        self._newest_local = 0  # our clock when ``newest`` was accepted
        # the refused messages' own stream: (our clock at its first, its last stamp, our clock
        # at its last, its length)
        self._chain: tuple[int, int, int, int] | None = None
        self.resyncs = 0

    def _consistent(self, stamp: int, prev_stamp: int, now: int, prev_local: int) -> bool:
        return 0 < stamp - prev_stamp <= now - prev_local + self._lead_ns

    def _check(self, msg: Any, now: int) -> Refusal | None:
        new = self.newest
        gap = msg.stamp_ns - new.stamp_ns
        if gap <= 0:
            return _DUPLICATE if gap == 0 else _OLD
        if gap > now - self._newest_local + self._lead_ns:
            return _AHEAD
        ep, ep_new = getattr(msg, "episode", None), getattr(new, "episode", None)
        if ep is not None and ep_new is not None and ep > ep_new + 1:
            return _EPISODE_AHEAD
        return None

    def _resync(self, msg: Any, now: int) -> bool:
        """Extend the refused messages' stream with ``msg``; True once it is long enough."""
        c = self._chain
        if c is not None and self._consistent(msg.stamp_ns, c[1], now, c[2]):
            c = (c[0], msg.stamp_ns, now, c[3] + 1)
        else:
            c = (now, msg.stamp_ns, now, 1)
        self._chain = c
        return c[3] >= self._resync_n and now - c[0] >= self._resync_ns

    def __call__(self, msg: Any) -> bool | Refusal:
        now = self._clock()
        with self._lock:
            if self.newest is not None:
                refusal = self._check(msg, now)
                if refusal is not None:
                    if not self._resync(msg, now):
                        return refusal
                    self.resyncs += 1
            self._chain = None
            prev, self.newest, self._newest_local = self.newest, msg, now
            if self._on_accept is not None:
                self._on_accept(prev, msg)
            return True


class ChunkOrder:
    """``accept`` filter for chunks (``chunk/policy``, ``chunk/planned``, ``chunk/exec``): refuses
    an exact duplicate (same request and sender stamp), a chunk older than the newest one accepted
    in its episode, one of an older episode, and one that can no longer take effect by the newest
    ``exec/state`` (δ beyond ``usable`` steps).

    ``state()`` is the receiver's own view of the executor (an ``ExecState``, or anything with
    ``episode``, ``step`` and ``last_request_id``). Against it, a chunk is also refused when it
    answers something not yet asked: an episode beyond the next (``episode_ahead``), an
    observation more than ``step_lead`` steps ahead (``step_ahead``), a request id beyond the
    newest issued (``id_ahead``, with ``id_lead`` for a state that lags its request). And the
    newest accepted chunk only bars older ones while the state confirms it: one that a later state
    still does not confirm (a forged future episode or id that got in) is forgotten as soon as a
    chunk the state does confirm arrives, so a single message cannot shut out the real stream.

    A new answer to the newest request (the executor re-sent it) passes; a copy of any answer
    already accepted does not. ``reset()`` forgets the order, for when the executor's stream
    restarted (its episodes and request ids begin again).
    """

    def __init__(
        self, usable: int | None, state: Callable[[], Any] | None = None, *, step_lead: int = 64, id_lead: int = 2
    ):
        self._lock = threading.Lock()
        self._usable = None if usable is None else int(usable)  # None: no lateness check
        self._state = state
        self._step_lead = int(step_lead)
        self._id_lead = int(id_lead)
        self._newest: tuple[int, int] | None = None  # (episode, request id)
        self._stamps: set[int] = set()  # sender stamps of the answers accepted for it
        self._newest_state = 0  # stamp of the state current when ``_newest`` was accepted
        self.resyncs = 0

    def reset(self) -> None:
        with self._lock:
            self._newest = None
            self._stamps = set()

    @staticmethod
    def _confirmed(key: tuple[int, int], ep: int, last_id: int, lead: int = 0) -> bool:
        return key[0] < ep or (key[0] == ep and (last_id < 0 or key[1] <= last_id + lead))

    def __call__(self, msg: Any) -> bool | Refusal:
        st = self._state() if self._state is not None else None
        key = (msg.episode, msg.request_id)
        last_id = -1
        if st is not None:
            last_id = int(getattr(st, "last_request_id", -1))
            if st.episode == msg.episode:
                if self._usable is not None and st.step + 1 - msg.obs_step > self._usable:
                    return _LATE
                if msg.obs_step > st.step + self._step_lead:
                    return _STEP_AHEAD
            if msg.episode > st.episode + 1:
                return _EPISODE_AHEAD
            if last_id >= 0 and msg.request_id > last_id + self._id_lead:
                return _ID_AHEAD
        with self._lock:
            # the newest is forgotten once a state newer than it still does not confirm it (a
            # state that merely lagged the chunk is not evidence), and only for a chunk that the
            # state confirms. A real answer routinely arrives before the first state that shows
            # its request (states come once a tick), so the chunk gets the ``id_lead`` slack: else
            # a stream whose answers always beat the state would stay shut out
            if (
                st is not None
                and self._newest is not None
                and getattr(st, "stamp_ns", 0) > self._newest_state
                and not self._confirmed(self._newest, st.episode, last_id)
                and self._confirmed(key, st.episode, last_id, self._id_lead)
            ):
                self._newest, self._stamps = None, set()
                self.resyncs += 1
            if self._newest is not None:
                if key < self._newest:
                    return _OLD
                if key == self._newest and msg.stamp_ns in self._stamps:
                    return _DUPLICATE
                if key != self._newest:
                    self._stamps = set()
            self._newest = key
            self._newest_state = getattr(st, "stamp_ns", 0) if st is not None else 0
            if len(self._stamps) < 64:  # a request is re-sent about once a second: a few answers each
                self._stamps.add(msg.stamp_ns)
            return True


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key; fills robot id, sequence number and stamp."""

    def __init__(self, transport: "Transport", msg_type: type[M], key: str, express: bool = True, block: bool = False):
        self.msg_type = msg_type
        self.key = key
        self._t = transport
        # DROP: a state-like value is superseded by the next one anyway, and a stalled subscriber
        # must never stall the publisher. BLOCK: for one-shot messages whose loss costs a cycle
        # (chunks), and wherever a run must be reproducible (stepped clock)
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pub = transport.session.declare_publisher(key, express=express, congestion_control=cc)
        self._seq = 0
        self._lock = threading.Lock()
        self._tx_key = f"tx/{msg_type.TOPIC}"

    def put(self, msg: M) -> int:
        """Encode and publish ``msg``; returns its sequence number."""
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        with self._lock:
            self._seq += 1
            seq = self._seq
        payload = encode(msg, robot_id=self._t.robot_id, seq=seq, stamp_ns=time.monotonic_ns())
        self._pub.put(payload)
        self._t.counters.inc(self._tx_key)
        return seq

    def undeclare(self) -> None:
        self._pub.undeclare()


class ThreadedPublisher(Generic[M]):
    """A waiting (``BLOCK``) publisher fed through a queue by a thread of its own: ``put`` never
    blocks its caller (a control thread), and a congested route delays the message instead of
    dropping it. For one-shot messages a realtime thread sends, whose loss costs a whole cycle
    (a policy request)."""

    def __init__(self, pub: TypedPublisher[M]) -> None:
        self._pub = pub
        self.msg_type, self.key = pub.msg_type, pub.key
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"send {pub.key}", daemon=True)
        self._thread.start()

    def put(self, msg: M) -> None:
        """Queue ``msg`` (TypeError for another type, at once, on the caller's thread)."""
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        self._q.put(msg)

    def _run(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                return
            try:
                self._pub.put(msg)
            except Exception as exc:  # a closed session at shutdown: nothing left to send to
                log.warning("%s: not sent: %s", self.key, exc)

    def undeclare(self, timeout: float = 1.0) -> None:
        """Send what is queued (for at most ``timeout`` s), stop the thread, undeclare."""
        self._q.put(None)
        self._thread.join(timeout)
        self._pub.undeclare()


class AsyncSubscription(Generic[M]):
    """Messages of one topic, delivered on an asyncio loop.

    ``latest_only`` keeps just the newest message (state topics); otherwise a bounded FIFO that
    drops the oldest when full (counted), so a slow consumer never blocks Zenoh.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int, latest_only: bool, counters: Counters, name: str):
        self._loop = loop
        self._latest_only = latest_only
        self._q: collections.deque[M] = collections.deque(maxlen=1 if latest_only else maxsize)
        self._event = asyncio.Event()
        self._counters = counters
        self._name = name
        self.sub: Any = None

    # called on the loop thread
    def _push(self, msg: M) -> None:
        if len(self._q) == self._q.maxlen:
            self._counters.inc(f"dropped/{self._name}" if not self._latest_only else f"superseded/{self._name}")
        self._q.append(msg)
        self._event.set()

    def offer(self, msg: M) -> None:
        """Thread-safe hand-over from the Zenoh callback thread."""
        try:
            self._loop.call_soon_threadsafe(self._push, msg)
        except RuntimeError:  # loop closed while shutting down
            pass

    def get_nowait(self) -> M | None:
        if self._q:
            msg = self._q.popleft()
            if not self._q:
                self._event.clear()
            return msg
        return None

    async def get(self, timeout: float | None = None) -> M | None:
        """The next message, or None after ``timeout`` seconds."""
        while not self._q:
            self._event.clear()
            try:
                await asyncio.wait_for(self._event.wait(), timeout)
            except asyncio.TimeoutError:
                return None
        return self.get_nowait()

    def __aiter__(self) -> "AsyncSubscription[M]":
        return self

    async def __anext__(self) -> M:
        msg = await self.get()
        assert msg is not None
        return msg

    def __len__(self) -> int:
        return len(self._q)


class Transport:
    """One Zenoh session of one service, bound to a robot id."""

    def __init__(
        self,
        config: StackConfig | ZenohConfig,
        robot_id: str | None = None,
        service: str = "anon",
        *,
        mode: str | None = None,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
    ):
        zc = config.zenoh if isinstance(config, StackConfig) else config
        self.robot_id = robot_id or (config.robot_id if isinstance(config, StackConfig) else "r1")
        self.service = service
        self.counters = Counters()
        self._log_times: dict[str, float] = {}
        self.session = open_session(zc, mode=mode, listen=listen, connect=connect)
        self._closed = False
        self._entities: list[Any] = []

    # ------------------------------------------------------------------ keys
    def key(self, topic: str) -> str:
        return topic_key(self.robot_id, topic)

    # ------------------------------------------------------------------ publish
    def publisher(
        self,
        msg_type: type[M],
        topic: str | None = None,
        *,
        express: bool = True,
        block: bool = False,
        threaded: bool = False,
    ) -> TypedPublisher[M] | ThreadedPublisher[M]:
        """A typed publisher; ``block=True`` waits for a congested route instead of dropping.
        ``threaded=True``: a :class:`ThreadedPublisher` (waiting, sent from a thread of its own)."""
        key = self.key(topic or msg_type.TOPIC)
        pub: TypedPublisher[M] | ThreadedPublisher[M] = TypedPublisher(
            self, msg_type, key, express=express, block=block or threaded
        )
        if threaded:
            pub = ThreadedPublisher(pub)
        self._entities.append(pub)
        return pub

    # ------------------------------------------------------------------ subscribe
    def _decoder(
        self, msg_type: type[M], deliver: Callable[[M], None], topic: str, accept: Callable[[M], bool] | None = None
    ) -> Callable[[zenoh.Sample], None]:
        counters = self.counters
        put = zenoh.SampleKind.PUT
        rx, rejected, errors = f"rx/{topic}", f"rejected/{topic}", f"handler_errors/{topic}"
        stale = f"stale/{topic}"
        robot_id = self.robot_id
        fields = set(msg_type.model_fields) | {"schema", "_type"}

        def on_sample(sample: zenoh.Sample) -> None:
            # runs on Zenoh's callback thread for every message: nothing here may block
            if sample.kind != put:
                return
            try:
                msg = decode(sample.payload.to_bytes(), msg_type)
            except DecodeError as exc:
                counters.inc(rejected)
                # per field (top level, named only if the type has it: the names stay a bounded
                # set, whatever keys a payload carries), so a monitor sees why
                top = (exc.field or "").split(".")[0]
                counters.inc(f"{rejected}/{top if top in fields else 'payload'}")
                self._log_limited(str(sample.key_expr), "rejected payload on %s: %s", str(sample.key_expr), exc)
                return
            except Exception as exc:  # a decoder gap must cost one payload, never the callback thread
                counters.inc(rejected)
                self._log_limited(
                    str(sample.key_expr),
                    "rejected payload on %s: %s: %s",
                    str(sample.key_expr),
                    type(exc).__name__,
                    exc,
                )
                return
            if msg.robot_id != robot_id:
                counters.inc(rejected)
                counters.inc(f"{rejected}/robot_id")
                key = str(sample.key_expr)
                self._log_limited(key, "rejected payload on %s: robot id %r, expected %r", key, msg.robot_id, robot_id)
                return
            if accept is not None:
                # before delivery, so a stale message can never displace a fresh one in a
                # latest-only slot or a bounded FIFO
                try:
                    ok = accept(msg)
                except Exception:
                    counters.inc(errors)
                    log.exception("filter for %s failed", sample.key_expr)
                    return
                if not ok:
                    counters.inc(stale)
                    reason = getattr(ok, "reason", None)
                    if reason:
                        counters.inc(f"{stale}/{reason}")
                    return
            counters.inc(rx)
            try:
                deliver(msg)
            except Exception:  # a handler bug must not kill Zenoh's thread
                counters.inc(errors)
                log.exception("handler for %s failed", sample.key_expr)

        return on_sample

    def _log_limited(self, key: str, fmt: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._log_times.get(key, -1e9) >= 1.0:  # at most one line per key per second
            self._log_times[key] = now
            log.warning(fmt, *args)

    def subscribe(
        self,
        msg_type: type[M],
        callback: Callable[[M], None],
        topic: str | None = None,
        accept: Callable[[M], bool] | None = None,
    ) -> Any:
        """Call ``callback(msg)`` on Zenoh's thread for each valid message (keep it short, never block).

        ``accept(msg)``, when given, runs first on the same thread; a message it refuses (a falsy
        result: False or a :class:`Refusal`) is counted as ``stale/<topic>`` (and
        ``stale/<topic>/<reason>``) and dropped (see :class:`StampOrder`).
        """
        t = topic or msg_type.TOPIC
        sub = self.session.declare_subscriber(self.key(t), self._decoder(msg_type, callback, t, accept))
        self._entities.append(sub)
        return sub

    def subscribe_async(
        self,
        msg_type: type[M],
        loop: asyncio.AbstractEventLoop | None = None,
        topic: str | None = None,
        *,
        maxsize: int = 64,
        latest_only: bool | None = None,
        accept: Callable[[M], bool] | None = None,
    ) -> AsyncSubscription[M]:
        t = topic or msg_type.TOPIC
        loop = loop or asyncio.get_running_loop()
        latest = msg_type.LATEST_ONLY if latest_only is None else latest_only
        asub: AsyncSubscription[M] = AsyncSubscription(loop, maxsize, latest, self.counters, t)
        asub.sub = self.subscribe(msg_type, asub.offer, t, accept)
        return asub

    # ------------------------------------------------------------------ liveliness
    def declare_alive(self, service: str | None = None) -> Any:
        token = self.session.liveliness().declare_token(alive_key(self.robot_id, service or self.service))
        self._entities.append(token)
        return token

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # already gone with a dead router: nothing to release
                pass
        self._entities.clear()
        self.session.close()

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
