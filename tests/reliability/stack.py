"""A full evaluation stack (router, robot_sim, inference, planner, refiner) for reliability tests.

The stack is the one ``lago eval`` runs (``stack_config`` + ``Launcher``), on a free loopback
port, with a probe session that records telemetry, ``exec/state``, ``episode`` and
``chunk/exec`` with the monotonic time each arrived. The router can run outside the launcher
(``own_router=True``) so a test can kill it and start it again on the same port.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from common.config import load_config
from common.episode_log import EpisodeLog, episode_paths
from common.messages import EpisodeEvent, ExecChunk, ExecState, Telemetry
from common.transport import Transport
from lago.eval.run import DEFAULT_CHECKPOINT, EvalSpec, stack_config
from lago.launcher import Launcher, stack_commands, wait_for_port
from tests.conftest import ROOT, free_port

SERVICES = ("robot_sim", "inference", "planner", "refiner")


@dataclass
class Record:
    """Messages seen by the probe, each with its arrival time (time.monotonic())."""

    telemetry: dict[str, list[tuple[float, Telemetry]]] = field(default_factory=lambda: {s: [] for s in SERVICES})
    states: list[tuple[float, ExecState]] = field(default_factory=list)
    chunks: list[tuple[float, ExecChunk]] = field(default_factory=list)
    episodes: list[tuple[float, EpisodeEvent]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def last_telemetry(self, service: str) -> Telemetry | None:
        with self.lock:
            t = self.telemetry[service]
            return t[-1][1] if t else None

    def last_state(self) -> ExecState | None:
        with self.lock:
            return self.states[-1][1] if self.states else None

    def accepted(self) -> int:
        """Chunks the executor has accepted so far (-1 before the first exec/state)."""
        st = self.last_state()
        return -1 if st is None else st.counters.get("chunks_accepted", 0)

    def telemetry_since(self, service: str, t0: float) -> list[Telemetry]:
        with self.lock:
            return [m for t, m in self.telemetry[service] if t >= t0]

    def states_since(self, t0: float) -> list[tuple[float, ExecState]]:
        with self.lock:
            return [(t, m) for t, m in self.states if t >= t0]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


class Stack:
    """Start with ``with Stack(...) as s:``; everything is stopped (and SIGKILLed if need be) on exit."""

    def __init__(
        self,
        tmp: Path,
        *,
        clock: str = "realtime",
        episodes: int = 1,
        seed: int = 1000,
        delay: int = 0,
        inject_latency_ms: float = 0.0,
        own_router: bool = False,
        extra_params: dict | None = None,
        probe: bool = True,
        name: str = "stack",
        stop_with_robot: bool = True,
        restart_backoff: float = 0.5,
        config: dict | None = None,
    ):
        self.dir = Path(tmp) / name
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log_dir = self.dir / "episodes"
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        spec = EvalSpec(
            checkpoint=str(DEFAULT_CHECKPOINT),
            clock=clock,
            episodes=episodes,
            seed=seed,
            delay=delay,
            inject_latency_ms=inject_latency_ms,
            device="cpu",
            extra_params=extra_params or {},
        )
        cfg = stack_config(spec, self.port, self.log_dir)
        for section, values in (config or {}).items():  # stack-level overrides, e.g. {"limits": {...}}
            cfg.setdefault(section, {}).update(values)
        # one torch thread: two cores are shared by every process of the stack
        cfg["services"]["inference"]["params"]["threads"] = 1
        self.cfg_path = self.dir / "stack.yaml"
        self.cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        self.cfg = load_config(self.cfg_path, env={})
        self.own_router = own_router
        self.want_probe = probe
        self.router: subprocess.Popen | None = None
        self.rec = Record()
        self.probe: Transport | None = None
        self._out = open(self.dir / "stack.log", "w")
        specs = stack_commands(self.cfg, str(self.cfg_path), router=False if own_router else None)
        # stop_with_robot=False keeps the other services (and their telemetry) up after the episodes
        self.launcher = Launcher(
            specs,
            router_listen=self.cfg.router.listen,
            out=self._out,
            exit_with="robot_sim" if stop_with_robot else None,
            min_backoff=restart_backoff,
        )
        self._thread: threading.Thread | None = None
        self._all_pids: set[int] = set()

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Stack":
        try:
            if self.own_router:
                self.start_router()
            self._thread = threading.Thread(target=self.launcher.run, name="launcher", daemon=True)
            self._thread.start()
            if self.want_probe:
                assert wait_for_port(self.endpoint, 20.0), "router did not open its port"
                self.probe = Transport(self.cfg, service="probe")
                self._subscribe()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _subscribe(self) -> None:
        rec, p = self.rec, self.probe
        now = time.monotonic

        def add(lst):
            def f(m):
                with rec.lock:
                    lst.append((now(), m))

            return f

        for s in SERVICES:
            p.subscribe(Telemetry, add(rec.telemetry[s]), topic=f"telemetry/{s}")
        p.subscribe(ExecState, add(rec.states))
        p.subscribe(ExecChunk, add(rec.chunks))
        p.subscribe(EpisodeEvent, add(rec.episodes))

    def start_router(self) -> None:
        self.router = subprocess.Popen(
            [sys.executable, "-m", "lago.cli", "router", "--config", str(self.cfg_path)],
            cwd=ROOT,
            stdout=self._out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self._all_pids.add(self.router.pid)

    def kill_router(self) -> None:
        assert self.router is not None
        os.kill(self.router.pid, signal.SIGKILL)
        self.router.wait()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop robot_sim first (it writes its episode log on a clean stop), then the rest."""
        c = self.launcher.child("robot_sim")
        c.signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while c.alive() and time.monotonic() < deadline:
            time.sleep(0.05)

    def __exit__(self, *exc) -> None:
        for c in self.launcher.children:
            if c.pid:
                self._all_pids.add(c.pid)
        if self.probe is not None:
            try:
                self.probe.close()
            except Exception:
                pass
            self.probe = None
        self.launcher.stop()
        if self._thread is not None:
            self._thread.join(30)
        self.launcher.shutdown()
        if self.router is not None and self.router.poll() is None:
            self.router.terminate()
            try:
                self.router.wait(5)
            except subprocess.TimeoutExpired:
                self.router.kill()
                self.router.wait()
        for pid in self._all_pids:  # leftovers of earlier incarnations (restarts) included
            if _pid_alive(pid):
                try:
                    os.killpg(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        self._out.close()

    # ------------------------------------------------------------------ helpers
    def pid(self, service: str) -> int | None:
        c = self.launcher.child(service)
        if c.pid:
            self._all_pids.add(c.pid)
        return c.pid if c.alive() else None

    def alive(self, service: str) -> bool:
        return self.launcher.child(service).alive()

    def log_text(self) -> str:
        self._out.flush()
        return (self.dir / "stack.log").read_text(errors="replace")

    def episode_log(self, episode: int = 0) -> EpisodeLog:
        return EpisodeLog.load(episode_paths(self.log_dir, episode)[0])
