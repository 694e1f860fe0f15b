"""The ``lago`` command: one entry point for every user-facing job.

Each sub-command lives in its own module with a ``main(argv)``; this file only dispatches, so
``lago <cmd> --help`` is the documentation of each.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("lago.launcher:main", "start the router and the stack's services (restarts crashed ones)"),
    "router": ("lago.router:main", "run a Zenoh router (a Python session in router mode)"),
    "status": ("lago.status:main", "list live services and their telemetry"),
    "clear-fault": ("lago.launcher:clear_fault_main", "clear the robot's latched driver fault (an operator's step)"),
    "serve": ("lago.cli:serve", "run one service in the foreground: lago serve NAME [--config FILE] ..."),
    "demo": ("lago.demo:main", "the main job: run the demo stack end to end"),
    "collect": ("services.robot_sim.collect:main", "record scripted demonstrations into a zarr dataset"),
    "train": ("services.inference.train:main", "train a policy variant on a dataset"),
    "export": ("services.inference.export:main", "copy a trained checkpoint to where it ships (--fp16: half the size)"),
    "eval": ("lago.eval.run:main", "evaluate a checkpoint through the multi-process stack"),
    "study": ("lago.eval.experiments.cli:main", "train for and run the paper's studies (Q1-Q3, long range)"),
    "soak": ("lago.soak:main", "run the stack in realtime for a while: RSS, starvation, loop period"),
    "bench": ("lago.cli:bench", "benchmarks: transport, executor, planner, refiner, inference, training, pipeline"),
}

BENCHES = {
    "transport": "lago.bench.transport:main",
    "executor": "lago.bench.executor:main",
    "planner": "lago.bench.planner:main",
    "refiner": "lago.bench.refiner:main",
    "inference": "lago.bench.inference:main",
    "training": "lago.bench.training:main",
    "pipeline": "lago.bench.pipeline:main",
}


def _load(target: str):
    mod, _, fn = target.partition(":")
    try:
        module = importlib.import_module(mod)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == mod or mod.startswith(exc.name + ".")):
            raise SystemExit(f"lago: {target.split(':')[0]} is not available in this build") from None
        raise
    return getattr(module, fn or "main")


def serve(argv: Sequence[str] | None = None) -> int:
    from common.config import load_config
    from lago.registry import resolve

    argv = list(argv or [])
    if not argv or argv[0] in ("-h", "--help"):
        from lago.registry import BUILTIN

        print("usage: lago serve NAME [--config FILE] [service options]\n\nservices: " + ", ".join(sorted(BUILTIN)))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    module = None
    if "--config" in rest:
        i = rest.index("--config")
        if i + 1 < len(rest):
            try:
                module = load_config(rest[i + 1]).service(name).module
            except (ValueError, FileNotFoundError) as exc:
                print(f"lago serve: {exc}", file=sys.stderr)
                return 2
    try:
        fn = resolve(name, module)
    except KeyError as exc:
        print(f"lago serve: {exc.args[0]}", file=sys.stderr)
        return 2
    return int(fn(rest) or 0)


def bench(argv: Sequence[str] | None = None) -> int:
    argv = list(argv or [])
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES:
        print(
            "usage: lago bench {" + ",".join(BENCHES) + "} [--json] [--config FILE] [--param SERVICE.KEY=VALUE] "
            "[options]\n\nEach measures the stack file's deployed configuration unless told otherwise; "
            "lago bench NAME --help for each."
        )
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return int(_load(BENCHES[argv[0]])(argv[1:]) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: lago COMMAND [options]   (lago COMMAND --help for each)\n\ncommands:")
        for name, (_, desc) in COMMANDS.items():
            print(f"  {name:<9} {desc}")
        return 0 if argv else 2
    cmd = argv[0]
    if cmd not in COMMANDS:
        print(f"lago: unknown command {cmd!r}; try lago --help", file=sys.stderr)
        return 2
    return int(_load(COMMANDS[cmd][0])(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
