"""``lago up``: the router and every configured service as separate OS processes.

Children are started with ``subprocess`` (fork + exec: a fresh interpreter, so no Zenoh state is
ever inherited), their output is prefixed with the service name, a crashed child is restarted
with exponential backoff, and Ctrl-C (or SIGTERM) stops the services first and the router last.

The command of each process comes from :func:`stack_commands`, which ``docker-compose.yml`` is
checked against, so the two launch paths cannot drift apart.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterator, Sequence

from common.config import StackConfig, load_config
from common.transport import Transport
from common.service import setup_logging

log = logging.getLogger("lago.up")

ROUTER = "router"


@dataclass
class ProcSpec:
    name: str
    argv: list[str]  # after "lago"
    env: dict[str, str] = field(default_factory=dict)


def stack_commands(
    cfg: StackConfig, config_path: str | None, only: Sequence[str] | None = None, router: bool | None = None
) -> list[ProcSpec]:
    """The processes of the stack, in start order, as ``lago`` sub-command argument lists."""
    cfg_args = ["--config", str(config_path)] if config_path else []
    specs: list[ProcSpec] = []
    if cfg.launch_router if router is None else router:
        specs.append(ProcSpec(ROUTER, ["router", *cfg_args]))
    for name, spec in cfg.services.items():
        if not spec.enabled or (only and name not in only):
            continue
        specs.append(ProcSpec(name, ["serve", name, *cfg_args, *spec.args], dict(spec.env)))
    return specs


class Child:
    def __init__(self, spec: ProcSpec, out: IO[str], color: int, backoff: float):
        self.spec = spec
        self.out = out
        self.color = color
        self.proc: subprocess.Popen[str] | None = None
        self.restarts = 0
        self.started_at = 0.0
        self.next_start = 0.0
        self.backoff = backoff
        self.finished = False  # exited 0 on its own: not restarted

    def start(self) -> None:
        # one BLAS thread per process: on a small machine BLAS thread pools in every service fight
        # over the same cores (scipy's L-BFGS went from ~7 ms to ~170 ms per plan)
        env = {
            "OPENBLAS_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            **os.environ,
            **self.spec.env,
            "PYTHONUNBUFFERED": "1",
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lago.cli", *self.spec.argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=env,
            start_new_session=True,
        )
        self.started_at = time.monotonic()
        threading.Thread(target=self._pump, args=(self.proc,), daemon=True).start()

    def _pump(self, proc: subprocess.Popen[str]) -> None:
        prefix = (
            f"\x1b[3{self.color}m{self.spec.name:>12}\x1b[0m | " if self.out.isatty() else f"{self.spec.name:>12} | "
        )
        assert proc.stdout is not None
        for line in proc.stdout:
            self.out.write(prefix + line)
            self.out.flush()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            try:
                os.killpg(self.proc.pid, sig)  # type: ignore[union-attr]
            except ProcessLookupError:
                pass


def wait_for_port(endpoint: str, timeout: float) -> bool:
    """Poll until ``tcp/host:port`` accepts connections."""
    if not endpoint.startswith(("tcp/", "tls/")):
        time.sleep(0.3)
        return True
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    host = host.strip("[]")
    if host in ("0.0.0.0", "::", ""):
        host = "127.0.0.1"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


class Launcher:
    """Runs a set of processes, restarting crashed ones, until asked to stop."""

    def __init__(
        self,
        specs: list[ProcSpec],
        router_listen: list[str] | None = None,
        out: IO[str] | None = None,
        max_backoff: float = 10.0,
        exit_with: str | None = None,
        min_backoff: float = 0.5,
    ):
        # min_backoff: the wait before the first restart of a crashed process (it doubles per crash
        # up to max_backoff and is forgotten after 30 s of health)
        if not (0.0 < min_backoff <= max_backoff):
            raise ValueError(f"need 0 < min_backoff <= max_backoff, got {min_backoff} and {max_backoff}")
        self.min_backoff = min_backoff
        self.children = [Child(s, out or sys.stdout, 1 + i % 6, min_backoff) for i, s in enumerate(specs)]
        self.router_listen = router_listen or []
        self.max_backoff = max_backoff
        self.exit_with = exit_with
        self.exit_code = 0
        self.interrupted = threading.Event()  # set by the handlers that background() installs
        self._stop = threading.Event()
        self._shutdown_lock = threading.Lock()

    def child(self, name: str) -> Child:
        for c in self.children:
            if c.spec.name == name:
                return c
        raise KeyError(name)

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def start_all(self) -> None:
        for c in self.children:
            if self._stop.is_set():
                break
            c.start()
            log.info("started %s (pid %d)", c.spec.name, c.pid)
            if c.spec.name == ROUTER and self.router_listen:
                if not wait_for_port(self.router_listen[0], 10.0):
                    log.error("router did not open %s within 10 s", self.router_listen[0])

    def supervise_once(self) -> None:
        now = time.monotonic()
        for c in self.children:
            if c.finished or c.alive():
                if c.alive() and now - c.started_at > 30.0:
                    c.backoff = self.min_backoff  # healthy for a while: forget earlier crashes
                continue
            if c.proc is not None and c.next_start == 0.0:
                rc = c.proc.returncode
                if rc == 0 and c.spec.name != ROUTER:
                    log.info("%s finished", c.spec.name)
                    c.finished = True
                    if c.spec.name == self.exit_with:
                        self.stop()
                    continue
                c.next_start = now + c.backoff
                log.warning("%s exited with code %s; restarting in %.1f s", c.spec.name, rc, c.backoff)
                c.backoff = min(c.backoff * 2, self.max_backoff)
                if c.spec.name == self.exit_with:
                    self.exit_code = rc or 1
            elif c.next_start and now >= c.next_start:
                c.next_start = 0.0
                c.restarts += 1
                c.start()
                log.info("restarted %s (pid %d, restart %d)", c.spec.name, c.pid, c.restarts)

    def run(self, duration: float | None = None) -> int:
        self.start_all()
        deadline = None if duration is None else time.monotonic() + duration
        try:
            while not self._stop.is_set():
                self.supervise_once()
                if deadline is not None and time.monotonic() >= deadline:
                    break
                self._stop.wait(0.1)
        finally:
            self.shutdown()
        return self.exit_code

    @contextlib.contextmanager
    def background(self, duration: float | None = None) -> Iterator[threading.Thread]:
        """Run the stack in a thread while the caller watches it; yields that thread.

        SIGINT and SIGTERM (when called from the main thread) only set ``interrupted`` and ask the
        stack to stop: no exception is raised at an arbitrary point of the caller. On leaving, the
        stack is stopped and every child is confirmed dead, whatever happened in between, because
        children run in their own sessions and would outlive this process otherwise.
        """
        th = threading.Thread(target=self.run, args=(duration,), name="launcher", daemon=True)
        old: dict[int, object] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, self._on_signal)
        th.start()
        try:
            yield th
        finally:
            self.stop()
            th.join()
            self.shutdown()  # idempotent: a no-op when run() already stopped everything
            for sig, handler in old.items():
                signal.signal(sig, handler)  # type: ignore[arg-type]

    def _on_signal(self, *_args: object) -> None:
        self.interrupted.set()
        self.stop()

    def shutdown(self, timeout: float = 5.0) -> None:
        with self._shutdown_lock:
            self._shutdown(timeout)

    def _shutdown(self, timeout: float) -> None:
        if not any(c.alive() for c in self.children):
            return
        # services first, so they close their sessions while the router still runs
        for group in (
            [c for c in self.children if c.spec.name != ROUTER],
            [c for c in self.children if c.spec.name == ROUTER],
        ):
            for c in group:
                c.signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout
            for c in group:
                while c.alive() and time.monotonic() < deadline:
                    time.sleep(0.02)
                if c.alive():
                    log.warning("%s did not stop in %.0f s; killing it", c.spec.name, timeout)
                    c.signal(signal.SIGKILL)
                    c.proc.wait()  # type: ignore[union-attr]
        log.info("stack stopped")


def open_probe(cfg: StackConfig, name: str, launcher: Launcher, timeout_s: float = 10.0) -> Transport | None:
    """A monitoring session on a stack that ``launcher`` runs, or None if it is stopping or unreachable.

    Services retry their router connection forever; a probe must not, or a stack stopped while
    starting (Ctrl-C in the first second) would leave its caller waiting on a router that is gone.
    """
    if launcher.interrupted.is_set() or launcher.stopping:
        return None
    extra = {**cfg.zenoh.extra, "connect/timeout_ms": int(timeout_s * 1000)}
    try:
        return Transport(cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"extra": extra})}), service=name)
    except Exception as exc:  # zenoh raises its own error type when the router cannot be reached
        log.warning("no monitoring session (%s); the stack runs on without it", exc)
        return None


def clear_fault(
    cfg: StackConfig, operator: str, note: str = "", timeout_s: float = 10.0, out: IO[str] | None = None
) -> int:
    """Ask robot_sim to clear its latched driver fault; 0 once it reports the latch clear.

    Returns 0 (cleared, or nothing was latched), 1 (no answer from robot_sim within
    ``timeout_s``). The answer is robot_sim's ``FaultStatus``; it starts its next episode (and
    resets the robot) right after.
    """
    from common.messages import ClearFault, FaultStatus

    out = out or sys.stdout
    seen: list[FaultStatus] = []
    lock = threading.Lock()

    def on_status(m: FaultStatus) -> None:  # Zenoh's thread: only record
        with lock:
            seen.append(m)

    with Transport(cfg, service="operator") as tr:
        tr.subscribe(FaultStatus, on_status)
        pub = tr.publisher(ClearFault, block=True)
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        was_latched = False
        sent_at = None
        while time.monotonic() < deadline:
            with lock:
                latest = seen[-1] if seen else None
            if latest is not None and latest.latched and not was_latched:
                was_latched = True
                out.write(f"latched fault (episode {latest.episode}, {latest.call or latest.kind}): {latest.reason}\n")
            if latest is not None and not latest.latched and sent_at is not None:
                out.write("fault cleared\n" if was_latched else "no fault latched\n")
                return 0
            # robot_sim publishes a latched fault every second: look before asking (1.5 s), then
            # ask, and again each second until it answers
            now = time.monotonic()
            if (was_latched or now - t0 > 1.5) and (sent_at is None or now - sent_at > 1.0):
                pub.put(ClearFault(operator=operator, note=note))
                sent_at = now
            time.sleep(0.05)
    out.write(f"no answer from robot_sim within {timeout_s:.0f} s (is it running with this config?)\n")
    return 1


def clear_fault_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago clear-fault",
        description="Clear the robot's latched driver fault after checking the robot and its surroundings. "
        "robot_sim then starts its next episode, which resets the robot (moves it to the start pose).",
    )
    p.add_argument("--config", help="stack config (default: $LAGO_CONFIG or config/stack.yaml)")
    p.add_argument("--operator", default=os.environ.get("USER", "operator"), help="who clears it (logged)")
    p.add_argument("--note", default="", help="a note for the log")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for robot_sim's answer")
    args = p.parse_args(argv)
    setup_logging("clear-fault")
    try:
        cfg = load_config(args.config or os.environ.get("LAGO_CONFIG"))
    except (ValueError, FileNotFoundError) as exc:
        log.error("%s", exc)
        return 2
    return clear_fault(cfg, args.operator, args.note, args.timeout)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago up",
        description="Start the Zenoh router and the stack's services as separate processes; restart crashed "
        "ones with backoff; Ctrl-C stops everything cleanly.",
    )
    p.add_argument("--config", help="stack config (default: $LAGO_CONFIG or config/stack.yaml)")
    p.add_argument("--only", help="comma-separated subset of services to start")
    p.add_argument("--no-router", action="store_true", help="do not start a router (connect to an existing one)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--exit-with", help="stop the stack when this service finishes")
    p.add_argument("--print", action="store_true", help="print the commands and exit")
    args = p.parse_args(argv)
    setup_logging("up")
    config_path = args.config or os.environ.get("LAGO_CONFIG")
    try:
        cfg = load_config(config_path)
    except (ValueError, FileNotFoundError) as exc:
        log.error("%s", exc)
        return 2
    if config_path is None and Path("config/stack.yaml").exists():
        config_path = "config/stack.yaml"
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    specs = stack_commands(cfg, config_path, only, router=False if args.no_router else None)
    if args.print:
        for s in specs:
            print(s.name, "lago", " ".join(s.argv))
        return 0
    launcher = Launcher(specs, router_listen=cfg.router.listen, exit_with=args.exit_with)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: launcher.stop())
    return launcher.run(args.duration)
