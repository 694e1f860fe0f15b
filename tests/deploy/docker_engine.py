"""A Docker engine, a base image and the project image for the compose tests.

- **Engine.** The running one if ``docker info`` answers; else, as root with ``dockerd`` installed,
  one started here (``--iptables=false --ip-forward=false``: no host firewall or routing change;
  containers reach each other on their compose networks, published ports go through Docker's
  userland proxy) and stopped again at the end. Otherwise the tests skip and say why.
- **Base image.** ``python:3.11-slim`` when the engine has it. Without a registry, a local one:
  ``debootstrap --variant=minbase`` of Debian bookworm with python3 and venv, plus this host's CA
  bundle (the one its package clients trust), made an image with ``docker import``. Tagged by a
  hash of that recipe, so a later run reuses it.
- **Project image.** ``docker/Dockerfile`` built with ``--network host`` (a build container on the
  ``--iptables=false`` bridge has no route out), tagged by a hash of the build context and the
  base: a later run with the same sources reuses it. Where pip on this host finds the CPU torch
  wheel in a local folder, that folder is served on loopback for the build (``TORCH_FIND_LINKS``);
  otherwise the Dockerfile's default torch index is used.
"""

from __future__ import annotations

import functools
import hashlib
import http.server
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from tests.deploy import ROOT

# what the image is built from: a change to any of these gives a new image tag
CONTEXT = (
    "docker/Dockerfile",
    "requirements.lock",
    "pyproject.toml",
    "README.md",
    "common",
    "services",
    "lago",
    "config",
)
BASE_PACKAGES = "python3,python3-venv,ca-certificates"
SUITE, MIRROR = "bookworm", "http://deb.debian.org/debian"
HOST_CA = Path("/etc/ssl/certs/ca-certificates.crt")
TORCH_SPEC = "torch==2.13.0"


class Unavailable(Exception):
    """No engine, base or image can be had here; the message says why (the tests skip with it)."""


def docker(*args: str, timeout: float = 60.0, check: bool = False, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout, **kw)
    if check and r.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    return r


def _engine_up() -> bool:
    try:
        return docker("info", "--format", "{{.ServerVersion}}", timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


class Engine:
    """The engine for the tests: found, or started here (and then stopped by ``close``)."""

    def __init__(self, workdir: Path):
        self.proc: subprocess.Popen | None = None
        if shutil.which("docker") is None:
            raise Unavailable("no docker client on PATH")
        if _engine_up():
            return
        if os.geteuid() != 0 or shutil.which("dockerd") is None:
            raise Unavailable("no Docker engine is running and this user cannot start one (needs root and dockerd)")
        log = open(workdir / "dockerd.log", "w")
        self.proc = subprocess.Popen(
            ["dockerd", "--iptables=false", "--ip-forward=false", "--pidfile", str(workdir / "dockerd.pid")],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and self.proc.poll() is None:
            if _engine_up():
                return
            time.sleep(0.5)
        tail = (workdir / "dockerd.log").read_text()[-1500:]
        self.close()
        raise Unavailable(f"dockerd did not start: {tail}")

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc = None


def _digest(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(hashlib.sha256(p).digest())
    return h.hexdigest()[:16]


def _has_image(ref: str) -> bool:
    return docker("image", "inspect", ref, timeout=30).returncode == 0


def base_image(workdir: Path) -> str:
    """``python:3.11-slim`` if the engine has it, else the local Debian base (built once)."""
    if _has_image("python:3.11-slim"):
        return "python:3.11-slim"
    ca = HOST_CA.read_bytes() if HOST_CA.exists() else b""
    tag = "lago-base:" + _digest(f"{SUITE} {MIRROR} minbase {BASE_PACKAGES}".encode(), ca)
    if _has_image(tag):
        return tag
    if shutil.which("debootstrap") is None:
        raise Unavailable("no base image: python:3.11-slim is not in the engine and debootstrap is not installed")
    root = Path(tempfile.mkdtemp(prefix="lago-base-", dir=workdir))
    try:
        r = subprocess.run(
            ["debootstrap", "--variant=minbase", f"--include={BASE_PACKAGES}", SUITE, str(root), MIRROR],
            capture_output=True,
            text=True,
            timeout=900,
        )
        if r.returncode != 0:
            raise Unavailable(f"debootstrap failed: {(r.stdout + r.stderr)[-1500:]}")
        if ca:  # the host's trust store: the package registries are reached the way the host reaches them
            (root / "etc/ssl/certs/ca-certificates.crt").write_bytes(ca)
        tar = subprocess.Popen(["tar", "-C", str(root), "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run(
            ["docker", "import", "--change", "ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt", "-", tag],
            stdin=tar.stdout,
            capture_output=True,
            text=True,
            timeout=600,
        )
        tar.wait(timeout=60)
        if imp.returncode != 0:
            raise RuntimeError(f"docker import failed: {imp.stderr}")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return tag


def _context_digest(base: str) -> str:
    files = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard", *CONTEXT],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    parts = [base.encode(), docker("image", "inspect", "--format", "{{.Id}}", base).stdout.encode()]
    for f in sorted(x for x in files if x):
        p = ROOT / f.decode()
        if p.is_file():
            parts += [f, p.read_bytes()]
    return _digest(*parts)


def local_torch_wheels() -> Path | None:
    """A folder pip's own configuration points at (``find-links``) that holds the CPU torch wheel."""
    dirs = [d for d in os.environ.get("PIP_FIND_LINKS", "").split() if d]
    r = subprocess.run(["python3", "-m", "pip", "config", "list"], capture_output=True, text=True, timeout=60)
    for line in r.stdout.splitlines():
        key, _, val = line.partition("=")
        if key.strip().endswith("find-links"):
            dirs += val.strip().strip("'\"").split()
    version = TORCH_SPEC.split("==")[1]
    for d in dirs:
        p = Path(d.removeprefix("file://"))
        if p.is_dir() and any(p.glob(f"torch-{version}+cpu-*.whl")):
            return p
    return None


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def project_image(workdir: Path) -> str:
    """The project image built from this tree (reused when the same sources built it before)."""
    base = base_image(workdir)
    tag = "lago:test-" + _context_digest(base)
    if _has_image(tag):
        return tag
    args = ["--build-arg", f"BASE_IMAGE={base}"]
    wheels = local_torch_wheels()
    server = None
    if wheels is not None:
        handler = functools.partial(_Quiet, directory=str(wheels))
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        args += [
            "--build-arg",
            "TORCH_INDEX=",
            "--build-arg",
            f"TORCH_FIND_LINKS=http://127.0.0.1:{server.server_port}/",
        ]
    try:
        log = workdir / "build.log"
        with open(log, "w") as out:
            r = subprocess.run(
                ["docker", "build", "--network", "host", "-f", "docker/Dockerfile", "-t", tag, *args, "."],
                cwd=ROOT,
                stdout=out,
                stderr=subprocess.STDOUT,
                timeout=1800,
            )
        if r.returncode != 0:
            raise RuntimeError(f"docker build failed:\n{log.read_text()[-3000:]}")
    finally:
        if server is not None:
            server.shutdown()
            server.server_close()
    # earlier test images of other sources: their layers above the lock's are dead weight
    old = docker("images", "lago", "--format", "{{.Repository}}:{{.Tag}}").stdout.split()
    stale = [t for t in old if t.startswith("lago:test-") and t != tag]
    if stale:
        docker("rmi", *stale, timeout=120)
    return tag
