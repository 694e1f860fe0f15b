"""config/zenoh/acl_router.json5 on a real router (loopback): who may publish the guarded topics.

Only the ``inference`` user may publish ``lago/*/chunk/policy`` and only ``robot_sim`` may
publish ``lago/*/policy/request`` and ``lago/*/fault``; everyone with credentials may publish
the open topics and subscribe to everything else; only ``operator`` (``lago clear-fault``) may
publish ``lago/*/control/clear_fault``, only ``robot_sim`` receives it, and ``operator`` may
otherwise only read ``lago/*/fault``; a session without valid credentials does not open.

Ordering makes "never arrives" checkable without sleeping: each publisher sends its guarded put
and then a marker on an open topic over the same session. One session's puts at one priority
reach a subscriber in order, so once the marker is in, a guarded put that the router let through
would already be there too.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest
import zenoh

from common.config import UsrPwdConfig, ZenohConfig
from common.transport import open_session
from lago.launcher import wait_for_port
from tests.conftest import free_port, wait_until
from tests.deploy import ROOT, _env

USERS = {"robot_sim": "pw-robot", "inference": "pw-inference", "planner": "pw-planner", "refiner": "pw-refiner",
         "status": "pw-status", "operator": "pw-operator"}


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    d = tmp_path_factory.mktemp("acl")
    (d / "certs").mkdir()
    (d / "certs" / "usrpwd.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # cwd = d: the config's dictionary_file path (certs/usrpwd.txt) is relative, as shipped
    proc = subprocess.Popen([sys.executable, "-m", "lago.cli", "router", "--listen", endpoint,
                             "--zenoh-config", str(ROOT / "config" / "zenoh" / "acl_router.json5")],
                            cwd=d, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for_port(endpoint, 20.0), f"router did not start: {proc.stderr.read() if proc.poll() is not None else ''}"
        yield endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


def _session(endpoint: str, user: str | None, password: str | None = None, timeout_ms: int = 5000):
    up = UsrPwdConfig(user=user, password=password if password is not None else USERS.get(user)) if user else UsrPwdConfig()
    return open_session(ZenohConfig(connect=[endpoint], usrpwd=up, extra={"connect/timeout_ms": timeout_ms}))


class Inbox:
    def __init__(self, session, keys: list[str]):
        self.got: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.subs = [session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample) -> None:
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return any(p == payload for _, p in self.got)

    def payloads(self, key: str) -> list[bytes]:
        with self._lock:
            return [p for k, p in self.got if k == key]


class Declared:
    """Puts through declared publishers, as ``common.transport`` sends them (express, blocking):
    the path ``lago clear-fault`` and robot_sim use, which may depend on the router announcing a
    matching subscriber."""

    def __init__(self, session):
        self._session = session
        self._pubs: dict = {}

    def put(self, key: str, payload: bytes) -> None:
        if key not in self._pubs:
            self._pubs[key] = self._session.declare_publisher(key, express=True,
                                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._pubs[key].put(payload)


def _send_until_seen(pub, inbox: Inbox, key: str, payload: bytes, timeout: float = 10.0) -> bool:
    """Put until the subscriber has it (subscriptions take a moment to reach the router)."""
    return wait_until(lambda: pub.put(key, payload) or inbox.has(payload), timeout, interval=0.1)


def test_only_inference_publishes_chunk_policy_and_only_the_executor_requests(acl_router):
    ep = acl_router
    listener = _session(ep, "planner")
    inf, rogue, executor = _session(ep, "inference"), _session(ep, "refiner"), _session(ep, "robot_sim")
    try:
        chunk, req, state = "lago/r1/chunk/policy", "lago/r1/policy/request", "lago/r1/exec/state"
        inbox = Inbox(listener, [chunk, req, state])
        # the legitimate publishers get through
        assert _send_until_seen(inf, inbox, chunk, b"chunk-from-inference"), "inference's chunk never arrived"
        assert _send_until_seen(executor, inbox, req, b"request-from-executor"), "the executor's request never arrived"
        # the rogue may use open topics: the marker proves its session and link work
        for i in range(5):
            rogue.put(chunk, b"rogue-chunk-%d" % i)
            rogue.put(req, b"rogue-request-%d" % i)
        assert _send_until_seen(rogue, inbox, state, b"rogue-marker"), "the rogue's open-topic put never arrived"
        # inference may not forge requests either
        inf.put(req, b"request-from-inference")
        assert _send_until_seen(inf, inbox, state, b"inference-marker")
        assert inbox.payloads(chunk) and set(inbox.payloads(chunk)) == {b"chunk-from-inference"}
        assert set(inbox.payloads(req)) == {b"request-from-executor"}
    finally:
        for s in (listener, inf, rogue, executor):
            s.close()


def test_only_the_operator_clears_a_fault_and_only_robot_sim_hears_it(acl_router):
    ep = acl_router
    operator, executor = _session(ep, "operator"), _session(ep, "robot_sim")
    planner, status = _session(ep, "planner"), _session(ep, "status")
    try:
        fault, clear, state = "lago/r1/fault", "lago/r1/control/clear_fault", "lago/r1/exec/state"
        # the planner asks for clear_fault before the topics it may read: the router takes one
        # session's declarations in order, so once fault arrives the clear_fault one is settled
        eaves = Inbox(planner, [clear, fault, state])
        ops = Inbox(operator, [fault])
        robot = Inbox(executor, [clear, fault, state])
        op_pub, ex_pub = Declared(operator), Declared(executor)
        # robot_sim's latch reaches the operator and the services
        assert _send_until_seen(ex_pub, ops, fault, b"fault-from-robot_sim"), "the operator never saw the fault"
        assert _send_until_seen(ex_pub, eaves, fault, b"fault-to-services"), "a service never saw the fault"
        # the operator's clear reaches robot_sim ...
        assert _send_until_seen(op_pub, robot, clear, b"clear-from-operator"), "robot_sim never got the clear"
        # ... and no one else: had the router routed it to the planner too, it would be queued on
        # the planner's link before this later put
        assert _send_until_seen(executor, eaves, state, b"marker-after-clear")
        assert eaves.payloads(clear) == []
        # services may neither clear the latch nor forge it (markers on an open topic, as above)
        for name, s in (("planner", planner), ("status", status)):
            s.put(clear, b"clear-from-" + name.encode())
            s.put(fault, b"fault-from-" + name.encode())
            assert _send_until_seen(s, robot, state, b"marker-" + name.encode()), f"{name}'s open-topic put never arrived"
        # the operator may not publish a service topic (its later clear proves the session works)
        op_pub.put(state, b"state-from-operator")
        assert _send_until_seen(op_pub, robot, clear, b"clear-again")
        assert set(robot.payloads(clear)) == {b"clear-from-operator", b"clear-again"}
        assert set(robot.payloads(fault)) <= {b"fault-from-robot_sim", b"fault-to-services"}
        assert b"state-from-operator" not in robot.payloads(state)
    finally:
        for s in (operator, executor, planner, status):
            s.close()


@pytest.mark.parametrize("user,password", [(None, None), ("intruder", "guess"), ("inference", "wrong-password")])
def test_sessions_without_valid_credentials_do_not_open(acl_router, user, password):
    with pytest.raises(Exception, match="Unable to connect"):
        _session(acl_router, user, password, timeout_ms=1500)
