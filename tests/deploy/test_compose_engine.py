"""``docker compose up`` for real: the shipped files, the project image, five containers.

The engine, the base image and the project image come from ``tests/deploy/docker_engine.py``
(started, built or reused there; skipped with the reason where no engine can be had). Each
layout runs under a compose project name of its own, with the shipped files plus only what a
test needs, all through the environment: the image tag, a free host port, and temp folders for
``runs/`` (and ``certs/``), owned by the containers' uid 1000 as the docs tell a user to do.

Default layout (``docker-compose.yml``): five services become healthy through their own
healthchecks; an episode reaches its end with metrics in the mounted ``runs/``; a crashed
inference process (SIGKILL to the container's init, as the kernel's OOM killer would send) is
restarted by the restart policy and chunks flow again; the router answers on loopback and not
on the host's other addresses; ``down`` leaves no container or network.

mTLS layout (``+ docker-compose.mtls.yml``): the same five healthy services with every link TLS;
inference is on the ``gpu`` network only and its chunks drive an episode; from that network a
client certificate of another authority, no client certificate, and plain TCP are refused,
while the inference certificate is accepted.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import free_port, wait_until
from tests.deploy import ROOT
from tests.deploy.docker_engine import Engine, Unavailable, docker, project_image

# the first test builds the base and the image on a fresh machine (about 4 min here)
pytestmark = pytest.mark.timeout(1500)

SERVICES = ("router", "robot_sim", "inference", "planner", "refiner")
UID = 1000  # the image's unprivileged user (docker/Dockerfile)


def _reporter(request):
    """Each check's line, shown as it passes even under ``pytest -q`` (the output names every
    check): written past pytest's output capture, which would otherwise keep it."""
    tr = request.config.pluginmanager.get_plugin("terminalreporter")
    capman = request.config.pluginmanager.get_plugin("capturemanager")
    if tr is None or capman is None:
        return print

    def say(msg: str) -> None:
        with capman.global_and_fixture_disabled():
            tr.write_line(msg)

    return say


@pytest.fixture
def say(request):
    return _reporter(request)


def _compose_cli() -> list[str] | None:
    if shutil.which("docker") and docker("compose", "version", timeout=20).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


@pytest.fixture(scope="module")
def image(tmp_path_factory, request):
    cli = _compose_cli()
    if cli is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is installed")
    work = tmp_path_factory.mktemp("docker")
    try:
        engine = Engine(work)
    except Unavailable as exc:
        pytest.skip(f"no Docker engine: {exc}")
    try:
        t0 = time.monotonic()
        try:
            tag = project_image(work)
        except Unavailable as exc:
            pytest.skip(str(exc))
        _reporter(request)(f"\n[compose] image {tag} ready in {time.monotonic() - t0:.0f} s")
        yield cli, tag
    finally:
        engine.close()


class Stack:
    """One compose project: its name, files, environment, and what ``docker`` says of it."""

    def __init__(self, cli: list[str], files: list[str], env: dict[str, str], runs: Path, say):
        self.name = f"lagotest{os.getpid()}{len(files)}"
        self.cli, self.files, self.env, self.runs, self.say = cli, files, env, runs, say

    def compose(self, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
        cmd = [*self.cli, "--project-directory", str(ROOT), "-p", self.name]
        for f in self.files:
            cmd += ["-f", str(ROOT / f)]
        return subprocess.run([*cmd, *args], cwd=ROOT, env=self.env, capture_output=True, text=True, timeout=timeout)

    def containers(self) -> dict[str, str]:
        """service -> container id, stopped ones included"""
        out = docker(
            "ps",
            "-a",
            "--filter",
            f"label=com.docker.compose.project={self.name}",
            "--format",
            '{{.ID}} {{.Label "com.docker.compose.service"}}',
        ).stdout
        return {svc: cid for cid, svc in (line.split() for line in out.splitlines() if line.strip())}

    def state(self, service: str) -> dict:
        cid = self.containers()[service]
        return json.loads(docker("inspect", "--format", "{{json .State}}", cid, check=True).stdout)

    def restarts(self, service: str) -> int:
        cid = self.containers()[service]
        return int(docker("inspect", "--format", "{{.RestartCount}}", cid, check=True).stdout)

    def health(self) -> dict[str, str]:
        out = {}
        for svc in self.containers():
            st = self.state(svc)
            out[svc] = st.get("Health", {}).get("Status", st["Status"])
        return out

    def episodes(self) -> dict[int, dict]:
        """Episode summaries robot_sim wrote into the mounted runs/."""
        out = {}
        for p in (self.runs / "compose" / "episodes").glob("episode_*.json"):
            try:
                rec = json.loads(p.read_text())
            except (OSError, ValueError):  # being written
                continue
            out[int(rec["episode"])] = rec
        return out

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "40", timeout=60).stdout[-6000:]


def _give_to_containers(p: Path) -> None:
    """Make ``p`` usable by the containers' user, as docs/DEPLOYMENT.md tells a user to."""
    if os.geteuid() == 0:
        os.chown(p, UID, UID)
    else:
        p.chmod(0o777 if p.is_dir() else 0o644)


def _up(cli, tag, files, tmp_path, say, extra_env=None) -> Stack:
    runs = tmp_path / "runs"
    runs.mkdir()
    _give_to_containers(runs)
    env = {
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
        "HOME": os.environ.get("HOME", "/tmp"),
        "DOCKER_LAGO_IMAGE": tag,
        "DOCKER_LAGO_PORT": str(free_port()),
        "DOCKER_LAGO_RUNS": str(runs),
        **(extra_env or {}),
    }
    stack = Stack(cli, files, env, runs, say)
    r = stack.compose("up", "-d", "--no-build", timeout=600)
    assert r.returncode == 0, f"compose up failed:\n{r.stdout}\n{r.stderr}"
    return stack


def _down(stack: Stack) -> None:
    r = stack.compose("down", "--volumes", "--remove-orphans", "--timeout", "10", timeout=180)
    assert r.returncode == 0, r.stderr
    left = stack.containers()
    nets = docker("network", "ls", "--filter", f"label=com.docker.compose.project={stack.name}", "-q").stdout.split()
    assert not left and not nets, f"left behind: containers {left}, networks {nets}"
    stack.say(f"[compose] {stack.name}: down, no container or network left")


def _wait_healthy(stack: Stack, timeout: float = 300.0) -> None:
    ok = wait_until(
        lambda: len(h := stack.health()) == len(SERVICES) and all(v == "healthy" for v in h.values()),
        timeout,
        interval=2.0,
    )
    assert ok, f"not all healthy after {timeout:.0f} s: {stack.health()}\n{stack.logs()}"
    ps = stack.compose("ps", timeout=60).stdout
    stack.say(f"[compose] {stack.name}: five services healthy\n{ps}")


def _wait_episode(stack: Stack, after: int = -1, timeout: float = 240.0) -> dict:
    """The first episode summary with an index above ``after`` and chunks executed."""
    found: dict = {}

    def done() -> bool:
        eps = stack.episodes()
        hits = [e for i, e in eps.items() if i > after and e.get("chunks", 0) > 0]
        if hits:
            found.update(min(hits, key=lambda e: e["episode"]))
        return bool(hits)

    assert wait_until(done, timeout, interval=2.0), f"no episode > {after} ended with chunks\n{stack.logs()}"
    return found


def _host_addresses() -> list[str]:
    r = subprocess.run(["ip", "-4", "-o", "addr", "show", "scope", "global"], capture_output=True, text=True)
    addrs = [f.split()[3].split("/")[0] for f in r.stdout.splitlines() if len(f.split()) > 3]
    return [a for a in addrs if not a.startswith("127.")]


def _reachable(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=2):
            return True
    except OSError:
        return False


def test_default_layout(image, tmp_path, say):
    cli, tag = image
    stack = _up(cli, tag, ["docker-compose.yml"], tmp_path, say)
    try:
        _wait_healthy(stack)

        ep = _wait_episode(stack)
        metrics = {k: ep[k] for k in ("outcome", "chunks", "starvation") if k in ep}
        say(f"[compose] episode {ep['episode']} ended in runs/ (written by uid {UID}): {metrics}")

        # a crash, not an operator's stop: `docker compose kill` is a manual stop, which Docker's
        # restart policy leaves alone by design
        before = max(stack.episodes(), default=-1)
        pid = stack.state("inference")["Pid"]
        os.kill(pid, 9)
        assert wait_until(lambda: stack.restarts("inference") >= 1 and stack.state("inference")["Running"], 60, 1.0)
        ep = _wait_episode(stack, after=before + 1)
        say(
            f"[compose] inference killed (SIGKILL), restarted by the policy "
            f"({stack.restarts('inference')} restart); episode {ep['episode']} ran {ep['chunks']} chunks after it"
        )

        port = int(stack.env["DOCKER_LAGO_PORT"])
        assert _reachable("127.0.0.1", port), "router not published on loopback"
        others = _host_addresses()
        assert others, "no non-loopback address on this host to check against"
        open_on = [a for a in others if _reachable(a, port)]
        assert not open_on, f"router reachable on {open_on}:{port}; the default must bind loopback only"
        say(f"[compose] router port {port}: open on 127.0.0.1, closed on {', '.join(others)}")
    finally:
        _down(stack)


def _certs(tmp_path: Path) -> Path:
    certs = tmp_path / "certs"
    r = subprocess.run(
        ["bash", str(ROOT / "scripts" / "make_certs.sh"), str(certs), "router,localhost,127.0.0.1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    for p in [certs, *certs.iterdir()]:  # the containers' user reads the keys (docker-compose.mtls.yml)
        _give_to_containers(p)
    return certs


def _probe(stack: Stack, tag: str, certs: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    """`lago status --service router` from a fresh container on the gpu network only."""
    args = ["run", "--rm", "--network", f"{stack.name}_gpu", "-v", f"{certs}:/app/certs:ro"]
    for k, v in {"LAGO_CONFIG": "config/compose_mtls.yaml", **env}.items():
        args += ["-e", f"{k}={v}"]
    args += [tag, "lago", "status", "--service", "router", "--config", "config/compose_mtls.yaml"]
    return docker(*args, timeout=120)


def test_mtls_layout(image, tmp_path, say):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (scripts/make_certs.sh needs it)")
    cli, tag = image
    certs = _certs(tmp_path)
    stack = _up(
        cli, tag, ["docker-compose.yml", "docker-compose.mtls.yml"], tmp_path, say, {"DOCKER_LAGO_CERTS": str(certs)}
    )
    try:
        _wait_healthy(stack)
        cid = stack.containers()["inference"]
        nets = json.loads(docker("inspect", "--format", "{{json .NetworkSettings.Networks}}", cid, check=True).stdout)
        assert set(nets) == {f"{stack.name}_gpu"}, nets
        ep = _wait_episode(stack)
        say(f"[compose] mTLS: inference on {sorted(nets)} only; episode {ep['episode']} ran {ep['chunks']} chunks")

        good = {
            "LAGO_ZENOH__TLS__CONNECT_CERTIFICATE": "certs/client-inference.pem",
            "LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY": "certs/client-inference-key.pem",
        }
        rogue = {
            "LAGO_ZENOH__TLS__CONNECT_CERTIFICATE": "certs/rogue-client.pem",
            "LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY": "certs/rogue-client-key.pem",
        }
        cases = {  # what -> (environment, accepted)
            "inference certificate": (good, True),
            "certificate of another CA": (rogue, False),
            "no client certificate": ({**good, "LAGO_ZENOH__TLS__ENABLE_MTLS": "false"}, False),
            "plain TCP": ({**good, "LAGO_ZENOH__CONNECT": "tcp/router:7447"}, False),
        }
        for what, (env, accept) in cases.items():
            r = _probe(stack, tag, certs, env)
            got = "accepted" if r.returncode == 0 else "refused"
            assert (r.returncode == 0) == accept, f"{what}: {got} ({r.returncode})\n{r.stdout}\n{r.stderr}"
            say(f"[compose] mTLS from the gpu network, {what}: {got}")
    finally:
        _down(stack)
