"""config/zenoh/acl_router.json5 on a real router (loopback): least privilege, cell by cell.

The policy is written out below (PUBLISHES, READS, LIVELINESS, own tokens), apart from
scripts/acl_config.py, which generates the shipped file. The matrix covers the six users and
every LAGO key of robot r1 (the nine topics, telemetry/<user>, alive/<user>):

- put: a user's put reaches a robot_sim subscriber exactly when the key is one of its outputs;
- receive: each user's subscriber gets the owner's put exactly where the user may read, and no
  subscriber gets anything beyond (allowed put) x (allowed read);
- token: a liveliness token reaches the watchers only when a service declares its own
  alive/<service>. A forged alive/inference (planner's, status's, ...) is never seen, by a
  liveliness subscriber or by a liveliness query;
- liveliness: who may watch (subscribe) and query the tokens.

One router and one run of the experiment serve every cell, and each cell is its own test, so a
failure names user, key and operation.

"Never arrives" is checked without sleeping, by ordering. One session's messages at one priority
reach the router in order, and the router handles each one before the next: it forwards a put
(queues it on the receivers' links) or drops it. Puts and liveliness queries go at the data
priority. Declarations (tokens, subscribers) go at a higher one, which can only make them
arrive earlier. So:

1. settle(sender): a liveliness query from the sender's own session. Once the answer is back,
   the router has handled everything that session sent before. The operator may not query, so
   its settle is a put on control/clear_fault that robot_sim's subscriber receives.
2. flush: once every sender has settled, robot_sim puts a marker on fault, which every user may
   read. On each receiver's link the router queues the marker after everything it forwarded
   before, so once every receiver has the marker, a message the router let through would
   already be there too.

Every put goes through a declared publisher (express, blocking, as common.transport sends),
and only after that publisher has seen a matching subscriber. The router announces every LAGO
subscription to every user, so a denied put really reaches the router (a client does not send a
put while it knows of no matching subscriber), and the router's check is the one tested.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.config import UsrPwdConfig, ZenohConfig
from common.messages import TOPICS as MESSAGE_TOPICS
from common.transport import open_session
from lago.launcher import wait_for_port
from tests.conftest import free_port, wait_until
from tests.deploy import ROOT, _env

SHIPPED = ROOT / "config" / "zenoh" / "acl_router.json5"
GENERATOR = ROOT / "scripts" / "acl_config.py"
R = "r1"
USERS = {
    "robot_sim": "pw-robot",
    "inference": "pw-inference",
    "planner": "pw-planner",
    "refiner": "pw-refiner",
    "status": "pw-status",
    "operator": "pw-operator",
}
SERVICES = ("robot_sim", "inference", "planner", "refiner")
TOPICS = (
    "policy/request",
    "chunk/policy",
    "chunk/planned",
    "chunk/exec",
    "exec/state",
    "scene",
    "episode",
    "fault",
    "control/clear_fault",
)
KEYS = TOPICS + tuple(f"telemetry/{u}" for u in USERS)

# ---- the policy
PUBLISHES = {
    "robot_sim": {"policy/request", "exec/state", "scene", "episode", "fault", "telemetry/robot_sim"},
    "inference": {"chunk/policy", "telemetry/inference"},
    "planner": {"chunk/planned", "telemetry/planner"},
    "refiner": {"chunk/exec", "telemetry/refiner"},
    "status": set(),
    "operator": {"control/clear_fault"},
}
OWNER = {k: u for u, keys in PUBLISHES.items() for k in keys}
READS = {u: set(KEYS) - {"control/clear_fault"} for u in (*SERVICES, "status")}
READS["robot_sim"] = set(KEYS)  # the clear restarts the robot: robot_sim alone receives it
READS["operator"] = {"fault"}
LIVELINESS = {*SERVICES, "status"}  # may watch and query lago/<robot>/alive/*


def own_token(user: str, name: str) -> bool:
    return user == name and user in SERVICES


PUT_CELLS = [(u, k) for u in USERS for k in KEYS]
RECEIVE_CELLS = [(u, k) for u in USERS for k in KEYS if k in OWNER]
TOKEN_CELLS = [(u, n) for u in USERS for n in USERS]


# ------------------------------------------------------------------ router and sessions
@contextlib.contextmanager
def _router(workdir: Path, config: Path, users: dict[str, str]):
    """``lago router`` with ``config``, run in ``workdir`` (the config's dictionary path is relative)."""
    (workdir / "certs").mkdir(parents=True, exist_ok=True)
    (workdir / "certs" / "usrpwd.txt").write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lago.cli", "router", "--listen", endpoint, "--zenoh-config", str(config)],
        cwd=workdir,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_for_port(endpoint, 20.0), (
            f"router did not start: {proc.stderr.read() if proc.poll() is not None else ''}"
        )
        yield endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    with _router(tmp_path_factory.mktemp("acl"), SHIPPED, USERS) as endpoint:
        yield endpoint


def _session(endpoint: str, user: str | None, password: str | None = None, timeout_ms: int = 5000):
    up = (
        UsrPwdConfig(user=user, password=password if password is not None else USERS.get(user))
        if user
        else UsrPwdConfig()
    )
    return open_session(ZenohConfig(connect=[endpoint], usrpwd=up, extra={"connect/timeout_ms": timeout_ms}))


class Peer:
    """One session of one user: declared publishers, what its subscribers and liveliness subscriber got."""

    def __init__(self, endpoint: str, user: str, password: str, robot: str = R, may_query: bool = True):
        self.user, self.robot, self.may_query = user, robot, may_query
        self.session = _session(endpoint, user, password)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []
        self.alive: list[tuple[str, str]] = []
        self._keep: list = []

    def subscribe(self, keys) -> None:
        self._keep += [self.session.declare_subscriber(k, self._on) for k in keys]

    def watch(self, pattern: str) -> None:
        self._keep.append(self.session.liveliness().declare_subscriber(pattern, self._on_alive))

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample) -> None:
        with self._lock:
            self.alive.append((str(sample.key_expr), "put" if sample.kind == zenoh.SampleKind.PUT else "delete"))

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return any(p == payload for _, p in self.samples)

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, p in self.samples]

    def tokens_seen(self) -> set[str]:
        with self._lock:
            return {k for k, kind in self.alive if kind == "put"}

    def publisher(self, key: str) -> zenoh.Publisher:
        if key not in self._pubs:
            self._pubs[key] = self.session.declare_publisher(
                key, express=True, congestion_control=zenoh.CongestionControl.BLOCK
            )
        return self._pubs[key]

    def put(self, key: str, payload: bytes) -> None:
        self.publisher(key).put(payload)

    def unmatched(self, keys) -> list[str]:
        """Keys whose publisher has no matching subscriber (yet)."""
        return [k for k in keys if not self.publisher(k).matching_status.matching]

    def query(self, pattern: str, timeout: float = 5.0) -> tuple[set[str], float]:
        t0 = time.monotonic()
        keys = {str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=timeout) if r.ok is not None}
        return keys, time.monotonic() - t0

    def declare_token(self, key: str) -> None:
        self._keep.append(self.session.liveliness().declare_token(key))

    def close(self) -> None:
        self.session.close()


class Barrier:
    """settle() and flush() of the module docstring, for one robot's peers."""

    def __init__(self, robot: str, executor: Peer, watcher: Peer, receivers: list[Peer]):
        # executor: a robot_sim session that publishes the flush markers (on fault);
        # watcher: a robot_sim session subscribed to control/clear_fault (the operator's settle)
        self.robot, self.executor, self.watcher, self.receivers = robot, executor, watcher, receivers
        self._n = 0

    def _marker(self, tag: str) -> bytes:
        self._n += 1
        return f"marker|{tag}|{self._n}".encode()

    def settle(self, peer: Peer) -> None:
        if peer.may_query:
            _, took = peer.query(f"lago/{self.robot}/alive/robot_sim", timeout=10.0)
            assert took < 9.0, f"{peer.user}'s liveliness query got no final answer (it timed out)"
        else:  # again until seen: a put before the publisher has a match is not sent (any later one does)
            m, key = self._marker(peer.user), f"lago/{self.robot}/control/clear_fault"
            assert wait_until(lambda: peer.put(key, m) or self.watcher.has(m), 10.0, interval=0.05), (
                f"{peer.user}'s settle put never reached robot_sim"
            )

    def flush(self) -> None:
        m, key = self._marker("flush"), f"lago/{self.robot}/fault"
        assert wait_until(
            lambda: self.executor.put(key, m) or all(p.has(m) for p in self.receivers), 10.0, interval=0.05
        ), f"the flush marker never reached {[p.user for p in self.receivers if not p.has(m)]}"


# ------------------------------------------------------------------ the experiment
class Matrix:
    def __init__(self):
        self.got: dict[str, set[tuple[str, str]]] = {}  # receiver -> {(sender, key)}
        self.forged_seen: dict[str, set[str]] = {}  # receiver -> alive keys seen while only forged tokens existed
        self.forged_queried: set[str] = set()
        self.real_seen: dict[str, set[str]] = {}  # receiver -> alive keys seen once the services declared theirs
        self.queried: dict[str, set[str]] = {}  # user -> alive keys its liveliness query returned
        self.unmatched: set[tuple[str, str]] = set()  # (sender, key) whose publisher never matched
        self.seconds = 0.0


def _payload(user: str, key: str) -> bytes:
    return f"{user}|{key}".encode()


@pytest.fixture(scope="module")
def matrix(acl_router):
    t0 = time.monotonic()
    ep = acl_router
    pub = {u: Peer(ep, u, p, may_query=u in LIVELINESS) for u, p in USERS.items()}
    rx = {u: Peer(ep, u, p, may_query=u in LIVELINESS) for u, p in USERS.items()}
    peers = [*pub.values(), *rx.values()]
    m = Matrix()
    try:
        for r in rx.values():
            r.subscribe([f"lago/{R}/{k}" for k in KEYS])
            r.watch(f"lago/{R}/alive/*")
        bar = Barrier(R, executor=pub["robot_sim"], watcher=rx["robot_sim"], receivers=list(rx.values()))
        # the subscriptions are in place (robot_sim's first: it receives the operator's settle)
        for u in sorted(USERS, key=lambda u: u != "robot_sim"):
            bar.settle(rx[u])
        # a publisher that no subscriber matches does not send: such a cell could not test the router
        keys = [f"lago/{R}/{k}" for k in KEYS]
        for p in pub.values():
            p.unmatched(keys)  # declares the publishers
        wait_until(lambda: not any([p.unmatched(keys) for p in pub.values()]), 5.0)
        m.unmatched = {(u, k.split("/", 2)[2]) for u, p in pub.items() for k in p.unmatched(keys)}

        # -- every user puts on every key
        for u, p in pub.items():
            for k in KEYS:
                p.put(f"lago/{R}/{k}", _payload(u, k))
        for p in pub.values():
            bar.settle(p)
        bar.flush()
        for v, r in rx.items():
            m.got[v] = {tuple(x.decode().split("|")) for x in r.payloads() if not x.startswith(b"marker|")}

        # -- liveliness, phase 1: every token that no one may declare (no real token exists yet)
        for u, p in pub.items():
            for n in USERS:
                if not own_token(u, n):
                    p.declare_token(f"lago/{R}/alive/{n}")
        for p in pub.values():
            bar.settle(p)
        bar.flush()
        m.forged_seen = {v: r.tokens_seen() for v, r in rx.items()}
        m.forged_queried, _ = rx["robot_sim"].query(f"lago/{R}/alive/*")

        # -- phase 2: each service's own token
        for s in SERVICES:
            pub[s].declare_token(f"lago/{R}/alive/{s}")
        for s in SERVICES:
            bar.settle(pub[s])
        bar.flush()
        m.real_seen = {v: r.tokens_seen() for v, r in rx.items()}
        for v, r in rx.items():
            # a loaded machine can let one query time out empty: ask again (at most 3 times)
            # where the user's subscriber did see the tokens
            for _ in range(3):
                m.queried[v], _ = r.query(f"lago/{R}/alive/*", timeout=3.0)
                if m.queried[v] or not m.real_seen[v]:
                    break

        m.seconds = time.monotonic() - t0
        yield m
    finally:
        for p in peers:
            p.close()


# ------------------------------------------------------------------ the cells
@pytest.mark.parametrize("user,key", PUT_CELLS, ids=[f"{u}-put-{k}" for u, k in PUT_CELLS])
def test_put(matrix, user, key):
    assert (user, key) not in matrix.unmatched, (
        f"the router never announced a subscriber of {key} to {user}, so its put was not even sent"
    )
    allowed = key in PUBLISHES[user]
    arrived = (user, key) in matrix.got["robot_sim"]
    assert arrived == allowed, (
        f"{user} put {key}: {'arrived' if arrived else 'dropped'}, policy says {'allow' if allowed else 'deny'}"
    )


@pytest.mark.parametrize("user,key", RECEIVE_CELLS, ids=[f"{u}-receive-{k}" for u, k in RECEIVE_CELLS])
def test_receive(matrix, user, key):
    allowed = key in READS[user]
    got = (OWNER[key], key) in matrix.got[user]
    assert got == allowed, (
        f"{user} receiving {key} (from {OWNER[key]}): {'got it' if got else 'nothing'}, "
        f"policy says {'allow' if allowed else 'deny'}"
    )


@pytest.mark.parametrize("user", list(USERS))
def test_nothing_else_reaches_a_subscriber(matrix, user):
    want = {(u, k) for u, k in PUT_CELLS if k in PUBLISHES[u] and k in READS[user]}
    assert matrix.got[user] == want, (
        f"extra: {sorted(matrix.got[user] - want)}, missing: {sorted(want - matrix.got[user])}"
    )


@pytest.mark.parametrize("user,name", TOKEN_CELLS, ids=[f"{u}-token-alive/{n}" for u, n in TOKEN_CELLS])
def test_liveliness_token(matrix, user, name):
    key = f"lago/{R}/alive/{name}"
    if own_token(user, name):
        assert key in matrix.real_seen["robot_sim"], (
            f"{user}'s own token never reached robot_sim's liveliness subscriber"
        )
    else:
        # declared while no real token existed: whoever saw the key saw the forgery
        seen_by = sorted(v for v, keys in matrix.forged_seen.items() if key in keys)
        assert not seen_by, f"{user}'s forged {key} reached the liveliness subscribers of {seen_by}"
        assert key not in matrix.forged_queried, f"{user}'s forged {key} answered a liveliness query"


@pytest.mark.parametrize("user", list(USERS))
def test_liveliness_subscribe_and_query(matrix, user):
    real = {f"lago/{R}/alive/{s}" for s in SERVICES}
    want = real if user in LIVELINESS else set()
    assert matrix.real_seen[user] == want, f"{user}'s liveliness subscriber saw {sorted(matrix.real_seen[user])}"
    assert matrix.queried[user] == want, f"{user}'s liveliness query returned {sorted(matrix.queried[user])}"


def test_the_matrix_is_fast(matrix):
    assert matrix.seconds < 60.0, f"the matrix took {matrix.seconds:.1f} s"


@pytest.mark.parametrize("user,password", [(None, None), ("intruder", "guess"), ("inference", "wrong-password")])
def test_sessions_without_valid_credentials_do_not_open(acl_router, user, password):
    with pytest.raises(Exception, match="Unable to connect"):
        _session(acl_router, user, password, timeout_ms=1500)


# ------------------------------------------------------------------ the generator and per-robot scoping
def _generate(*args: str) -> str:
    r = subprocess.run(
        [sys.executable, str(GENERATOR), *args], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_the_shipped_file_is_the_generators_output_for_every_robot():
    assert SHIPPED.read_text() == _generate(), (
        "config/zenoh/acl_router.json5 drifted: regenerate it with "
        "python scripts/acl_config.py > config/zenoh/acl_router.json5"
    )


def test_every_message_topic_is_in_the_policy():
    # a new message type needs a line in the policy (and a cell here) before it can be sent at all
    assert set(MESSAGE_TOPICS) == set(TOPICS) | {"telemetry"}


def test_a_per_robot_config_keeps_robots_apart(tmp_path):
    config = tmp_path / "acl_fleet.json5"
    _generate("r1", "r2", "-o", str(config))
    users = {f"{u}@{r}": f"pw-{u}-{r}" for r in ("r1", "r2") for u in USERS}
    with _router(tmp_path, config, users) as ep:
        opened: list[Peer] = []

        def peer(user: str, robot: str) -> Peer:
            opened.append(Peer(ep, f"{user}@{robot}", users[f"{user}@{robot}"], robot, may_query=user in LIVELINESS))
            return opened[-1]

        try:
            ex1, ex2, inf1, inf2, status1 = (
                peer("robot_sim", "r1"),
                peer("robot_sim", "r2"),
                peer("inference", "r1"),
                peer("inference", "r2"),
                peer("status", "r1"),
            )
            rx1, rx2 = peer("robot_sim", "r1"), peer("robot_sim", "r2")
            for r in (rx1, rx2):
                # both robots' keys: the router refuses the other robot's subscriptions
                r.subscribe([f"lago/{rob}/{k}" for rob in ("r1", "r2") for k in ("chunk/policy", "fault")])
                r.watch("lago/r1/alive/*")
                r.watch("lago/r2/alive/*")
            b1, b2 = Barrier("r1", ex1, rx1, [rx1]), Barrier("r2", ex2, rx2, [rx2])
            b1.settle(rx1)
            b2.settle(rx2)
            # each robot's chunk/policy has a subscriber that both inference users know of: every put is sent
            keys = ["lago/r1/chunk/policy", "lago/r2/chunk/policy"]
            assert wait_until(lambda: not inf1.unmatched(keys) and not inf2.unmatched(keys), 10.0), (
                f"unmatched: {inf1.unmatched(keys)}, {inf2.unmatched(keys)}"
            )
            for src in (inf1, inf2):  # each robot's inference on its own robot, and on the other one
                for rob in ("r1", "r2"):
                    src.put(f"lago/{rob}/chunk/policy", f"{src.user}|{rob}".encode())
            inf2.declare_token("lago/r1/alive/inference")  # the other robot's token
            status1.declare_token("lago/r1/alive/inference")
            b1.settle(inf1)
            b2.settle(inf2)
            b1.settle(status1)
            b1.flush()
            b2.flush()

            def chunks(rx: Peer) -> set[bytes]:
                return {p for p in rx.payloads() if not p.startswith(b"marker|")}

            assert chunks(rx1) == {b"inference@r1|r1"} and chunks(rx2) == {b"inference@r2|r2"}
            assert rx1.tokens_seen() == set() and rx2.tokens_seen() == set()
            # the real token reaches its own robot's robot_sim, and not the other robot's
            inf1.declare_token("lago/r1/alive/inference")
            b1.settle(inf1)
            b1.flush()
            b2.flush()
            assert rx1.tokens_seen() == {"lago/r1/alive/inference"} and rx2.tokens_seen() == set()
            # the plain user names are not in a per-robot dictionary
            with pytest.raises(Exception, match="Unable to connect"):
                _session(ep, "inference", USERS["inference"], timeout_ms=1500)
        finally:
            for p in opened:
                p.close()


# ------------------------------------------------------------------ the whole stack under the ACL
def _lago(args: list[str], stack: Path, cwd: Path, user: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {k: v for k, v in _env().items() if not k.startswith("LAGO_")}
    env.update({"LAGO_ZENOH__USRPWD__USER": user, "LAGO_ZENOH__USRPWD__PASSWORD": USERS[user]})
    return subprocess.run(
        [sys.executable, "-m", "lago.cli", *args, "--config", str(stack)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_the_stack_runs_under_the_acl(tmp_path, tmp_path_factory):
    """``lago up`` with the ACL router and each service as its own user: stepped episodes run; then
    ``lago status`` as status sees every service and its telemetry, and ``lago clear-fault`` as
    operator gets robot_sim's answer (nothing latched)."""
    import yaml

    from tests.deploy import tiny_checkpoint

    ckpt = tiny_checkpoint(tmp_path_factory.getbasetemp())
    (tmp_path / "certs").mkdir()
    (tmp_path / "certs" / "usrpwd.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = yaml.safe_load((ROOT / "config" / "stack.yaml").read_text())
    cfg["zenoh"]["connect"] = [endpoint]
    cfg["router"] = {"listen": [endpoint], "config_file": str(SHIPPED)}
    cfg["services"]["robot_sim"]["params"].update(
        driver="ideal",
        driver_params={"time_limit_s": 3.0},
        obstacles=False,
        clock="stepped",
        delay=1,
        episodes=0,
        seed=1000,
        log_dir=str(tmp_path / "episodes"),
        wait_timeout_s=90.0,
        chunk_timeout_s=30.0,
    )
    cfg["services"]["inference"]["params"].update(checkpoint=str(ckpt), device="cpu", threads=1)
    for name in SERVICES:
        cfg["services"][name]["env"] = {"LAGO_ZENOH__USRPWD__USER": name, "LAGO_ZENOH__USRPWD__PASSWORD": USERS[name]}
    stack = tmp_path / "stack.yaml"
    stack.write_text(yaml.safe_dump(cfg, sort_keys=False))
    env = {k: v for k, v in _env().items() if not k.startswith("LAGO_")}
    first = tmp_path / "episodes" / "episode_0000.json"
    t0 = time.monotonic()
    log = open(tmp_path / "up.log", "w")
    up = subprocess.Popen(
        [sys.executable, "-m", "lago.cli", "up", "--config", str(stack)],
        cwd=tmp_path,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        assert wait_until(lambda: first.exists() or up.poll() is not None, 180, interval=0.5) and first.exists(), (
            f"no episode finished under the ACL:\n{(tmp_path / 'up.log').read_text()[-4000:]}"
        )
        summary = json.loads(first.read_text())
        assert summary["outcome"] in ("success", "failure", "timeout"), summary  # finished, not aborted
        assert summary["chunks"] >= 3, summary
        st = _lago(["status", "--json", "--wait", "1.5"], stack, tmp_path, "status")
        assert st.returncode == 0, st.stdout + st.stderr
        snap = json.loads(st.stdout)
        assert snap["router"]["alive"] and all(snap.get(s, {}).get("alive") for s in SERVICES), snap
        assert all((snap[s].get("telemetry") or {}).get("service") == s for s in SERVICES), snap
        cf = _lago(["clear-fault", "--timeout", "20"], stack, tmp_path, "operator")
        assert cf.returncode == 0 and "no fault latched" in cf.stdout, cf.stdout + cf.stderr
        print(
            f"stack under the ACL: first episode {summary['outcome']} with {summary['chunks']:.0f} chunks, "
            f"{time.monotonic() - t0:.1f} s in all"
        )
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGTERM)  # lago up stops its services, then the router
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
        log.close()
