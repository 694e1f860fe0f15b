"""The one configuration system: a typed stack file (YAML or TOML) plus environment overrides.

Precedence, lowest first: model defaults < the stack file < environment variables.
Environment variables are ``LAGO_<SECTION>__<KEY>`` (double underscore between levels, case
insensitive), for example::

    LAGO_ROBOT_ID=arm2
    LAGO_ZENOH__CONNECT=tcp/10.0.0.5:7447          # lists: comma separated
    LAGO_SERVICES__INFERENCE__PARAMS__DEVICE=cuda

Values are parsed as YAML scalars/lists (``true``, ``3``, ``[1, 2]``), so types follow the model.
Each service validates its own ``params`` section with its own model (``ServiceSpec.params``).

Where each default lives, once (``tests/test_defaults.py`` fails on a second copy):

- shared timing and limits (dt, T_p, v_max, the workspace, ...): :class:`TimingConfig` and
  :class:`LimitsConfig` here; algorithm objects that need them default to :data:`DEFAULT_TIMING`
  and :data:`DEFAULT_LIMITS` and are built from the stack's values by their service;
- an algorithm's own parameters: its dataclass (``SceneParams``, ``RefineParams``, ...), whose
  defaults are the deployed ones. A service's ``Params`` model exposes some of them by name (the
  keys of ``services.<name>.params`` and ``--param``) and takes each default from the dataclass.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.keys import check_id

ENV_PREFIX = "LAGO_"
DEFAULT_STACK = Path(__file__).resolve().parent.parent / "config" / "stack.yaml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TlsConfig(_Strict):
    """Zenoh ``transport/link/tls`` keys, passed through unchanged (paths to PEM files)."""

    root_ca_certificate: str | None = None
    listen_private_key: str | None = None
    listen_certificate: str | None = None
    enable_mtls: bool | None = None
    connect_private_key: str | None = None
    connect_certificate: str | None = None
    verify_name_on_connect: bool | None = None


class UsrPwdConfig(_Strict):
    """Zenoh ``transport/auth/usrpwd`` keys."""

    user: str | None = None
    password: str | None = None
    dictionary_file: str | None = None


class ZenohConfig(_Strict):
    mode: Literal["peer", "client", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    #: a JSON5/YAML zenoh config file applied first (ACLs and other advanced settings)
    config_file: str | None = None
    tls: TlsConfig = Field(default_factory=TlsConfig)
    usrpwd: UsrPwdConfig = Field(default_factory=UsrPwdConfig)
    #: raw key -> value insertions applied last, e.g. {"transport/link/tx/lease": 3000}
    extra: dict[str, Any] = Field(default_factory=dict)


class RouterConfig(_Strict):
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    config_file: str | None = None


class TimingConfig(_Strict):
    dt: float = Field(0.1, gt=0)
    control_hz: float = Field(100.0, gt=0)
    T_p: int = Field(16, ge=2)
    T_o: int = Field(2, ge=1)
    T_a: int = Field(8, ge=1)
    T_f: int = Field(4, ge=1)
    #: steps between the newest exec/state and the first step a new chunk can take effect at
    #: (the planner and refiner splice there; the executor is that far ahead when it arrives)
    splice_lead: int = Field(1, ge=0, le=8)


class LimitsConfig(_Strict):
    workspace_lo: tuple[float, float, float] = (0.25, -0.45, 0.02)
    workspace_hi: tuple[float, float, float] = (0.80, 0.45, 0.60)
    v_max: float = Field(0.6, gt=0)  # m/s per axis
    a_max: float = Field(3.0, gt=0)  # m/s^2 per axis
    #: the deceleration the braking toward the workspace faces plans with (m/s^2; a value above
    #: a_max acts as a_max, so a slow arm's lower a_max needs no change here): an arm lags its
    #: commands, so it must be asked to stop sooner than a_max would allow
    a_face: float = Field(0.5, gt=0)
    #: the commands keep this far inside the box (m): the arm's path between commands is not
    #: straight, and no deceleration covers that; 6 mm is the smallest tried that held the
    #: simulated hand inside over 30 seeds (reports/reliability.md)
    face_margin: float = Field(0.006, ge=0)
    #: the commanded orientation turns at most this fast (rad/s; the demonstrations peak at 1.25)
    w_max: float = Field(2.0, gt=0)
    #: the commanded tool axis (the orientation's third column, the approach direction) stays
    #: within this angle (rad) of straight down, world -z. The demonstrations tilt it at most 7
    #: degrees; a forged orientation pointing the hand sideways or up swung the simulated wrist
    #: into the table and the hand out of the box (reports/reliability.md). None: no cone
    max_tilt: float | None = Field(0.6, gt=0, le=math.pi)
    #: following-error stop: the measured end effector more than ``following_error_m`` from the
    #: last command for ``following_error_s`` (wall-clock on the realtime clock) brakes the robot
    #: to a hold and latches, as a driver fault does. Normal tracking lag in the simulator stays
    #: under 0.08 m (reports/reliability.md); pressing against an obstacle reaches 0.3 m
    following_error_m: float = Field(0.15, gt=0)
    following_error_s: float = Field(0.1, gt=0)


class WatchdogConfig(_Strict):
    """The executor's driver watchdog (docs/HARDWARE.md): every driver call is timed.

    ``read_state``, ``command`` and, on hardware, ``advance`` must return within ``budget_ms``;
    ``observe`` is timed and reported but not held to it (cameras). A call over the budget is
    logged (a warning at most once a second) and counted. ``policy``: ``degrade`` keeps running;
    ``abort`` stops the episode as a driver fault once ``abort_after`` consecutive ticks had a
    call over the budget (realtime clock only: the stepped clock pauses the world).
    """

    budget_ms: float = Field(5.0, gt=0)
    policy: Literal["degrade", "abort"] = "abort"
    abort_after: int = Field(3, ge=1)


class ServiceSpec(_Strict):
    """One process of the stack."""

    enabled: bool = True
    #: "package.module" whose ``main(argv)`` runs the service; defaults to the built-in one
    module: str | None = None
    args: list[str] = Field(default_factory=list)
    params: dict[str, Any] = Field(default_factory=dict)
    env: dict[str, str] = Field(default_factory=dict)


class StackConfig(_Strict):
    robot_id: str = "r1"
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    router: RouterConfig = Field(default_factory=RouterConfig)
    timing: TimingConfig = Field(default_factory=TimingConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    watchdog: WatchdogConfig = Field(default_factory=WatchdogConfig)
    #: what ``lago up`` launches, in this order (the router first, when ``launch_router``)
    launch_router: bool = True
    services: dict[str, ServiceSpec] = Field(default_factory=dict)

    @field_validator("robot_id")
    @classmethod
    def _rid(cls, v: str) -> str:
        return check_id("robot_id", v)

    def service(self, name: str) -> ServiceSpec:
        return self.services.get(name, ServiceSpec())


#: the defaults, for algorithm objects built outside a stack (benchmarks, tests, notebooks): the
#: same values a stack without a file runs with
DEFAULT_TIMING = TimingConfig()
DEFAULT_LIMITS = LimitsConfig()
DEFAULT_WATCHDOG = WatchdogConfig()


def _read_file(path: Path) -> dict[str, Any]:
    text = path.read_text()
    if path.suffix == ".toml":
        data = tomllib.loads(text)
    else:
        data = yaml.safe_load(text) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the top level must be a mapping")
    return data


def _set_path(d: dict[str, Any], path: list[str], value: Any) -> None:
    for k in path[:-1]:
        nxt = d.get(k)
        if not isinstance(nxt, dict):
            nxt = {}
            d[k] = nxt
        d = nxt
    d[path[-1]] = value


def _parse_env_value(raw: str, current: Any) -> Any:
    if isinstance(current, list) and not raw.strip().startswith("["):
        return [yaml.safe_load(x) if x.strip() else x for x in raw.split(",") if x.strip()]
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError:
        return raw


def _get_path(d: Any, path: list[str]) -> Any:
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def env_overrides(env: dict[str, str] | None = None, defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """The nested override dict that ``LAGO_*`` variables describe."""
    env = os.environ if env is None else env
    out: dict[str, Any] = {}
    for key, raw in env.items():
        if not key.upper().startswith(ENV_PREFIX) or key.upper() in ("LAGO_CONFIG",):
            continue
        path = [p.lower() for p in key[len(ENV_PREFIX) :].split("__") if p]
        if not path or path[0] not in StackConfig.model_fields:
            continue  # another LAGO_* variable (LAGO_LOG, LAGO_SLOW, ...), not a config key
        # timing keys keep their case (T_p, ...)
        if path[0] == "timing" and len(path) == 2:
            path[1] = {k.lower(): k for k in TimingConfig.model_fields}.get(path[1], path[1])
        _set_path(out, path, _parse_env_value(raw, _get_path(defaults or {}, path)))
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, env: dict[str, str] | None = None) -> StackConfig:
    """Load the stack config: ``path``, else ``$LAGO_CONFIG``, else ``config/stack.yaml`` if present."""
    env = os.environ if env is None else env
    if path is None:
        path = env.get("LAGO_CONFIG") or (DEFAULT_STACK if DEFAULT_STACK.exists() else None)
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"stack config {p} does not exist")
        data = _read_file(p)
    defaults = _merge(StackConfig().model_dump(), data)
    data = _merge(data, env_overrides(env, defaults))
    try:
        return StackConfig.model_validate(data)
    except Exception as exc:  # pydantic's message names the key; say which file it came from
        raise ValueError(f"invalid stack config ({path or 'defaults'}): {exc}") from None
