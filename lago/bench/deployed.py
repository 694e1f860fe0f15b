"""The deployed configuration for a benchmark: the stack file's service params, as a service reads them.

Every ``lago bench`` measures what ``lago up`` would run unless told otherwise. A bench loads the
stack config the way a service does (:func:`common.config.load_config`: ``--config``, else
``$LAGO_CONFIG``, else ``config/stack.yaml``, then ``LAGO_*`` environment overrides), applies its
``--param SERVICE.KEY=VALUE`` overrides (the convention of ``lago eval``), validates them with the
service's own params model, and derives the algorithm parameters with the function the service's
``server.py`` uses. The JSON output carries what was used under ``"config"``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from common.config import StackConfig, load_config

__all__ = ["add_config_args", "stack_from_args", "service_params", "describe", "config_source"]


def add_config_args(p: argparse.ArgumentParser, services: str) -> None:
    """``--config`` and ``--param`` (``services``: which services' params apply, for the help)."""
    from lago.eval.run import parse_param

    p.add_argument(
        "--config",
        help="stack config whose service params are measured (default: $LAGO_CONFIG or "
        "config/stack.yaml, with LAGO_* overrides, as the services load it)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        type=parse_param,
        help=f"override one service parameter ({services}), e.g. planner.r_ee=0.05 (YAML value; repeatable)",
    )


def stack_from_args(args: argparse.Namespace) -> StackConfig:
    """The stack config with the ``--param`` overrides applied; raises ValueError naming a bad key."""
    from lago.eval.run import check_params

    cfg = load_config(getattr(args, "config", None))
    extra: dict[str, dict[str, Any]] = {}
    for svc, key, value in getattr(args, "param", None) or []:
        extra.setdefault(svc, {})[key] = value
    check_params(extra)
    if not extra:
        return cfg
    services = dict(cfg.services)
    for svc, params in extra.items():
        spec = cfg.service(svc)
        services[svc] = spec.model_copy(update={"params": {**spec.params, **params}})
    return cfg.model_copy(update={"services": services})


def service_params(cfg: StackConfig, name: str, model: type):
    """``model(**services.<name>.params)``: the service's validated params, as its ``__init__`` builds them."""
    try:
        return model(**dict(cfg.service(name).params))
    except Exception as exc:  # pydantic names the key
        raise ValueError(f"services.{name}.params: {exc}") from None


def describe(obj: Any) -> Any:
    """JSON-able view of params (pydantic models, dataclasses, tuples, paths)."""
    if hasattr(obj, "model_dump"):
        return describe(obj.model_dump())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: describe(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): describe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [describe(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


def config_source(args: argparse.Namespace) -> str:
    """Which stack file the figures come from (for the JSON output)."""
    import os

    from common.config import DEFAULT_STACK

    path = (
        getattr(args, "config", None)
        or os.environ.get("LAGO_CONFIG")
        or (str(DEFAULT_STACK) if DEFAULT_STACK.exists() else None)
    )
    if path is None:
        return "defaults"
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
