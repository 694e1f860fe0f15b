"""``lago eval``: rollouts through the real multi-process stack, then metrics, tables and plots.

Every rollout goes through the five processes of the stack (router, robot_sim with the executor,
inference, planner, refiner) over Zenoh on a free loopback port; nothing is short-circuited in
one process. The stack's own output goes to ``runs/<name>/stack.log``; per-episode logs to
``runs/<name>/episodes/``; the summary table, JSON and plots to ``runs/<name>/``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shlex
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import yaml

from common.config import load_config
from common.messages import EpisodeEvent, ExecChunk, ExecState, Telemetry
from common.transport import Transport
from lago.eval.policy_check import HELD_OUT_SEED
from lago.launcher import Launcher, open_probe, stack_commands
from services.inference.server import InferenceParams

_INFERENCE = InferenceParams.model_fields  # the service's defaults, which EvalSpec passes on

log = logging.getLogger("lago.eval")
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CHECKPOINT = ROOT / "checkpoints" / "pick_place_la_cfg"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class EvalSpec:
    task: str = "pick_place"
    checkpoint: str = str(DEFAULT_CHECKPOINT)
    planner: str = "goal"
    refiner: str = "on"
    clock: str = "stepped"
    delay: int = 0
    shift: int = 0
    episodes: int = 10
    seed: int = HELD_OUT_SEED
    obstacles: bool = False
    guidance: float = _INFERENCE["guidance"].default
    inject_latency_ms: float = _INFERENCE["inject_latency_ms"].default
    device: str = "auto"
    record: str | None = None
    name: str | None = None
    extra_params: dict = field(default_factory=dict)

    def run_name(self) -> str:
        if self.name:
            return self.name
        path = Path(self.checkpoint)
        ck = path.name
        if ck.startswith("ckpt_"):  # a training run's checkpoint: every run has a ckpt_0006000
            ck = f"{path.parent.name}_{ck}"
        obst = "_obst" if self.obstacles else ""
        return f"{self.task}{obst}_{ck}_{self.planner}_ref{self.refiner}_{self.clock}_d{self.delay}_s{self.shift}"


def stack_config(spec: EvalSpec, port: int, log_dir: Path) -> dict:
    """The stack file of one evaluation: the same services ``lago up`` runs, on a private port."""
    endpoint = f"tcp/127.0.0.1:{port}"
    sim = {
        "task": spec.task,
        "obstacles": spec.obstacles,
        "episodes": spec.episodes,
        "seed": spec.seed,
        "clock": spec.clock,
        "delay": spec.delay,
        "shift": spec.shift,
        "log_dir": str(log_dir),
    }
    if spec.record:
        sim["record"] = spec.record
    sim.update(camera_params(spec.checkpoint))
    cfg = {
        "robot_id": "eval",
        "zenoh": {"mode": "client", "connect": [endpoint]},
        "router": {"listen": [endpoint]},
        "services": {
            "robot_sim": {"params": sim},
            "inference": {
                "params": {
                    "checkpoint": spec.checkpoint,
                    "guidance": spec.guidance,
                    "device": spec.device,
                    "inject_latency_ms": spec.inject_latency_ms,
                }
            },
            "planner": {"params": {"mode": spec.planner}},
            "refiner": {"params": {"mode": "minco" if spec.refiner == "on" else "bypass"}},
        },
    }
    for svc, params in spec.extra_params.items():
        cfg["services"].setdefault(svc, {"params": {}})["params"].update(params)
    return cfg


def camera_params(checkpoint: str) -> dict:
    """robot_sim params an image checkpoint needs (render its cameras at its image size); {} for
    a low-dim one, or where the checkpoint cannot be read (the inference service reports that)."""
    from services.inference.policy import resolve_checkpoint

    try:
        model = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text())["model"]
    except (ValueError, OSError, KeyError):
        return {}
    cams = list(model.get("cameras") or [])
    if not cams:
        return {}
    return {"images": True, "cameras": cams, "image_size": int(model.get("image_size", [96, 96])[0])}


class StatusLine:
    """A one-line live view of the run (episode, step, δ, inference ms, chunk source) on stderr."""

    def __init__(self, transport: Transport, episodes: int, live: bool, services=()):
        self.episodes = episodes
        self.live = live and sys.stderr.isatty()
        self.state: ExecState | None = None
        self.chunk: ExecChunk | None = None
        self.ended: list[EpisodeEvent] = []
        #: each service's newest telemetry (a dict assignment is atomic: safe from Zenoh's thread)
        self.telemetry: dict[str, Telemetry] = {}
        transport.subscribe(ExecState, lambda m: setattr(self, "state", m))
        transport.subscribe(ExecChunk, lambda m: setattr(self, "chunk", m))
        transport.subscribe(EpisodeEvent, lambda m: self.ended.append(m) if m.event == "end" else None)
        for name in services:
            transport.subscribe(
                Telemetry, lambda m: self.telemetry.__setitem__(m.service, m), topic=f"telemetry/{name}"
            )
        self._last = ""

    def render(self) -> str:
        s, c = self.state, self.chunk
        done = len(self.ended)
        ok = sum(1 for e in self.ended if e.outcome == "success")
        parts = [f"episodes {done}/{self.episodes} ({ok} ok)"]
        if s is not None:
            parts.append(f"ep {s.episode} step {s.step:3d} δ {s.delta_last:2d} T_d {s.t_d}")
        if c is not None:
            parts.append(
                f"inference {c.inference_ms:5.1f} ms plan {c.plan_ms:4.1f} ms refine {c.refine_ms:4.1f} ms source {c.source}"
            )
        return " | ".join(parts)

    def show(self) -> None:
        line = self.render()
        if self.live:
            sys.stderr.write("\r\x1b[2K" + line[:200])
            sys.stderr.flush()
        elif len(self.ended) and line.split(" | ")[0] != self._last:
            sys.stderr.write(line.split(" | ")[0] + "\n")
        self._last = line.split(" | ")[0]


def run_eval(
    spec: EvalSpec, runs_dir: Path = ROOT / "runs", live: bool = True, command: str = ""
) -> tuple[dict, list, Path]:
    """Run the rollouts; returns (aggregate metrics, per-episode metrics, run directory)."""
    ck = Path(spec.checkpoint)
    if not ck.is_absolute() and not ck.exists() and (ROOT / ck).exists():
        spec.checkpoint = str(ROOT / ck)
    spec.checkpoint = str(Path(spec.checkpoint).resolve())
    if not Path(spec.checkpoint).exists():
        raise FileNotFoundError(f"checkpoint {spec.checkpoint} does not exist")
    run_dir = runs_dir / spec.run_name()
    with _run_dir_lock(run_dir):
        return _run_locked(spec, run_dir, live, command)


@contextlib.contextmanager
def _run_dir_lock(run_dir: Path):
    """Hold ``run_dir`` for one evaluation: two at once would delete and mix each other's
    episode logs. A lock left by a process that is gone is taken over."""
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / ".lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid > 0 and _alive(pid):
                raise RuntimeError(
                    f"run directory {run_dir} is in use by the evaluation in process {pid}; "
                    "give this one another --name"
                ) from None
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        break
    else:
        raise RuntimeError(f"could not lock {run_dir}")
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _run_locked(spec: EvalSpec, run_dir: Path, live: bool, command: str) -> tuple[dict, list, Path]:
    from lago.eval.metrics import aggregate, episode_metrics, load_run

    ep_dir = run_dir / "episodes"
    if ep_dir.exists():
        for f in ep_dir.glob("episode_*"):
            f.unlink()
    ep_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    cfg_path = run_dir / "stack.yaml"
    cfg_path.write_text(yaml.safe_dump(stack_config(spec, port, ep_dir), sort_keys=False))
    cfg = load_config(cfg_path)
    with open(run_dir / "stack.log", "w") as out:
        launcher = Launcher(
            stack_commands(cfg, str(cfg_path)), router_listen=cfg.router.listen, out=out, exit_with="robot_sim"
        )
        probe = status = None
        with launcher.background() as th:
            try:
                time.sleep(0.3)
                probe = open_probe(cfg, "eval_probe", launcher)
                status = StatusLine(probe, spec.episodes, live, cfg.services) if probe is not None else None
                while th.is_alive():
                    if status is not None:
                        status.show()
                    th.join(0.2)
                if status is not None:
                    status.show()
                if live and sys.stderr.isatty():
                    sys.stderr.write("\n")
            finally:
                if probe is not None:
                    probe.close()
    if launcher.interrupted.is_set():
        raise KeyboardInterrupt
    if status is not None:
        # what each service counted (messages received, refused, dropped; work caps; latencies):
        # where a request or an answer went missing shows here, not in the episode logs
        tele = {
            n: t.model_dump(mode="json", exclude={"schema_version", "robot_id", "seq", "stamp_ns"})
            for n, t in status.telemetry.items()
        }
        (run_dir / "telemetry.json").write_text(json.dumps(tele, indent=1, sort_keys=True))
    episodes = load_run(ep_dir)
    if not episodes:
        raise RuntimeError(f"no episode finished; see {run_dir / 'stack.log'}")
    scale = action_scale(spec.checkpoint)
    per_ep = [episode_metrics(log, summary, scale=scale) for log, summary in episodes]
    agg = aggregate(per_ep)
    try:
        from lago.eval.report import write_report

        write_report(ep_dir, per_ep, agg, title=spec.run_name(), command=command, out_dir=run_dir)
    except Exception as exc:  # plots are a convenience; metrics are already computed
        log.warning("report not written: %s", exc)
    return agg, per_ep, run_dir


def action_scale(checkpoint: str):
    """(lo, hi) of the checkpoint's action normalizer, for CON on normalized actions."""
    from lago.eval.metrics import action_scale_from_normalizer
    from services.inference.policy import resolve_checkpoint

    ck = resolve_checkpoint(checkpoint)
    return action_scale_from_normalizer(json.loads((ck / "normalizer.json").read_text())["action"])


def _json_num(v):
    """NaN (e.g. ATR with no success) is not JSON: report it as null."""
    return None if isinstance(v, float) and v != v else v


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lago eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default=EvalSpec.task)
    p.add_argument(
        "--checkpoint", default=str(DEFAULT_CHECKPOINT.relative_to(ROOT)), help="checkpoint or run directory"
    )
    p.add_argument("--planner", choices=["none", "local", "goal"], default=EvalSpec.planner)
    p.add_argument("--refiner", choices=["on", "off"], default=EvalSpec.refiner)
    p.add_argument("--clock", choices=["stepped", "realtime"], default=EvalSpec.clock)
    p.add_argument(
        "--delay", type=int, default=EvalSpec.delay, help="stepped clock: chunk for step t takes effect at t + d"
    )
    p.add_argument(
        "--shift", type=int, default=EvalSpec.shift, help="force a shift of the future-action condition by s steps"
    )
    p.add_argument("--episodes", type=int, default=EvalSpec.episodes)
    p.add_argument("--seed", type=int, default=EvalSpec.seed, help="seed of the first episode (demonstrations use 0..)")
    p.add_argument("--obstacles", action="store_true", help="the unseen-obstacles variant")
    p.add_argument("--guidance", type=float, default=EvalSpec.guidance, help="CFG guidance scale w")
    p.add_argument("--inject-latency-ms", type=float, default=EvalSpec.inject_latency_ms)
    p.add_argument("--device", default=EvalSpec.device)
    p.add_argument("--record", help="write a video of camera ext0 (mp4)")
    p.add_argument("--name", help="run name (default: from the settings)")
    p.add_argument("--runs-dir", default=str(ROOT / "runs"))
    p.add_argument("--json", action="store_true", help="print the aggregate metrics as one JSON object")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        type=parse_param,
        help="override one service parameter, e.g. refiner.time_mode=fixed (YAML value; repeatable)",
    )
    return p


SERVICES = ("robot_sim", "inference", "planner", "refiner")
#: each service's parameter model, to refuse a bad --param before any process starts (a service
#: that fails its own validation would only be restarted over and over by the launcher)
PARAM_MODELS = {
    "robot_sim": "services.robot_sim.server:RobotSimParams",
    "inference": "services.inference.server:InferenceParams",
    "planner": "services.planner.server:PlannerParams",
    "refiner": "services.refiner.server:RefinerParams",
}


def check_params(extra: dict) -> None:
    """Raise ValueError naming the key when an override is not a parameter of its service or
    has a value the service would refuse."""
    import importlib

    from pydantic import ValidationError

    for svc, params in extra.items():
        mod, _, cls = PARAM_MODELS[svc].partition(":")
        model = getattr(importlib.import_module(mod), cls)
        for key, value in params.items():
            if key not in model.model_fields:
                raise ValueError(
                    f"--param {svc}.{key}: {svc} has no parameter {key!r} "
                    f"(it has: {', '.join(sorted(model.model_fields))})"
                )
            try:
                model.__pydantic_validator__.validate_assignment(model.model_construct(), key, value)
            except ValidationError as exc:
                msg = exc.errors()[0].get("msg", str(exc))
                raise ValueError(f"--param {svc}.{key}={value!r}: {msg}") from None


def parse_param(text: str) -> tuple[str, str, object]:
    """``service.key=value`` -> (service, key, value); the value is parsed as YAML."""
    import yaml

    name, sep, raw = text.partition("=")
    svc, dot, key = name.strip().partition(".")
    if not sep or not dot or not key:
        raise argparse.ArgumentTypeError(f"expected SERVICE.KEY=VALUE, got {text!r}")
    if svc not in SERVICES:
        raise argparse.ArgumentTypeError(f"unknown service {svc!r} (one of {', '.join(SERVICES)})")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not valid YAML ({exc})") from None
    return svc, key, value


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    spec = EvalSpec(
        task=args.task,
        checkpoint=args.checkpoint,
        planner=args.planner,
        refiner=args.refiner,
        clock=args.clock,
        delay=args.delay,
        shift=args.shift,
        episodes=args.episodes,
        seed=args.seed,
        obstacles=args.obstacles,
        guidance=args.guidance,
        inject_latency_ms=args.inject_latency_ms,
        device=args.device,
        record=args.record,
        name=args.name,
    )
    for svc, key, value in args.param:
        spec.extra_params.setdefault(svc, {})[key] = value
    try:
        check_params(spec.extra_params)
    except ValueError as exc:
        print(f"lago eval: {exc}", file=sys.stderr)
        return 2
    command = "lago eval " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[2:]))
    try:
        agg, _, run_dir = run_eval(spec, Path(args.runs_dir), live=not args.json, command=command)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"lago eval: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lago eval: interrupted; the stack was stopped", file=sys.stderr)
        return 130
    if args.json:
        keys = ["episodes", "sr", "atr_s", "con", "con_pos_m", "isj", "collisions", "starvation", "stale"]
        print(json.dumps({k: _json_num(agg[k]) for k in keys}))
    else:
        from lago.eval.report import print_table

        print_table(agg)
        print(f"report: {run_dir}/summary.md")
    return 0
