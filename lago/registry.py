"""Names of the services ``lago serve`` and ``lago up`` know, and the module that runs each.

A stack config may point a service at any other module (``services.<name>.module``), which is
how a hardware driver replaces ``robot_sim`` without touching this table.
"""

from __future__ import annotations

import importlib
from typing import Callable, Sequence

BUILTIN: dict[str, str] = {
    "robot_sim": "services.robot_sim.server:main",
    "inference": "services.inference.server:main",
    "planner": "services.planner.server:main",
    "refiner": "services.refiner.server:main",
    # the two-process transport demo (a heartbeat talker and a listener)
    "demo_talker": "lago.transport_demo:talker_main",
    "demo_listener": "lago.transport_demo:listener_main",
}


def resolve(name: str, module: str | None = None) -> Callable[[Sequence[str] | None], int]:
    """The ``main(argv)`` of service ``name`` (``module`` overrides, as "pkg.mod" or "pkg.mod:func")."""
    target = module or BUILTIN.get(name)
    if target is None:
        raise KeyError(f"unknown service {name!r}; known: {', '.join(sorted(BUILTIN))} (or set services.{name}.module)")
    mod_name, _, func = target.partition(":")
    mod = importlib.import_module(mod_name)
    fn = getattr(mod, func or "main", None)
    if fn is None:
        raise KeyError(f"{mod_name} has no function {func or 'main'}")
    return fn
