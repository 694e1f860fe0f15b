"""The episode log: what the executor's host records of one episode, and the only code that knows
how it is stored.

robot_sim writes ``episode_NNNN.npz`` (arrays, read without pickle) and ``episode_NNNN.json`` (the
summary its ``end`` event carries) per episode; metrics, reports, studies and tests read them
through :class:`EpisodeLog`. Two kinds of rows:

- per command tick (M rows): ``t`` the command's send time (s, the executor's clock), ``tau``
  its step time, ``step``, ``cmd`` (M, 10) the command, ``ee_pos`` (M, 3) the measured end
  effector before it, ``chunk`` the request id driving it (-1 none), ``flags`` (``FLAG_*`` of
  ``common.execution``);
- per chunk boundary (B rows, one per answer that reached the executor): ``request_id``,
  ``obs_step``, ``effect`` (the step it took effect at), ``delta`` (δ), ``accepted``,
  ``committed`` (B, T_f, 10) the plan it replaced (NaN where none), ``new`` (B, T_f, 10) its first
  T_f actions, ``source``/``trigger`` (the planner's), ``goal`` (B, 3), ``refined``, ``arrival``
  (the step time, in steps, it reached the executor), ``latency_ms`` (B, 3): the inference, planning and
  refining times the chunk carries (NaN where it carries none), which tell a late answer's cause,
  and ``held``: the steps an episode's first answer was shifted later (its latency is δ + held);

and the episode's ``obstacles`` (the ``scene`` format). On disk the command fields carry the
prefix ``log_``, the boundary fields ``b_``, and ``schema`` the version. Version 1 (files without
``schema``) had the same fields, some of them missing in the oldest logs (those load as None); a
newer version than this build's is refused with a message naming both.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SCHEMA_VERSION", "EpisodeLog", "as_episode_log", "episode_paths"]

SCHEMA_VERSION = 2

#: field -> (on-disk key, dtype) per command tick and per boundary
_COMMAND = {
    "t": np.float64,
    "tau": np.float64,
    "step": np.int64,
    "cmd": np.float64,
    "ee_pos": np.float64,
    "chunk": np.int64,
    "flags": np.int64,
}
_BOUNDARY = {
    "request_id": np.int64,
    "obs_step": np.int64,
    "effect": np.int64,
    "delta": np.int64,
    "accepted": bool,
    "committed": np.float64,
    "new": np.float64,
    "source": str,
    "trigger": str,
    "goal": np.float64,
    "refined": bool,
    "arrival": np.float64,
    "latency_ms": np.float64,
    "held": np.int64,
}
#: the stage times a chunk carries, in the order of ``latency_ms``'s columns
_LATENCIES = ("inference_ms", "plan_ms", "refine_ms")
_REQUIRED = ("cmd", "committed", "new", "delta", "accepted")


def _key(name: str) -> str:
    return ("log_" if name in _COMMAND else "b_") + name


@dataclass(frozen=True)
class EpisodeLog:
    """One episode's record (see the module docstring for every field). Fields an old log lacks
    are None; the five that every log has are required."""

    cmd: np.ndarray
    committed: np.ndarray
    new: np.ndarray
    delta: np.ndarray
    accepted: np.ndarray
    t: np.ndarray | None = None
    tau: np.ndarray | None = None
    step: np.ndarray | None = None
    ee_pos: np.ndarray | None = None
    chunk: np.ndarray | None = None
    flags: np.ndarray | None = None
    request_id: np.ndarray | None = None
    obs_step: np.ndarray | None = None
    effect: np.ndarray | None = None
    source: np.ndarray | None = None
    trigger: np.ndarray | None = None
    goal: np.ndarray | None = None
    refined: np.ndarray | None = None
    arrival: np.ndarray | None = None
    latency_ms: np.ndarray | None = None
    held: np.ndarray | None = None
    obstacles: list = field(default_factory=list)
    schema: int = SCHEMA_VERSION

    # ------------------------------------------------------------------ building
    @classmethod
    def from_executor(cls, executed: Mapping[str, Any], boundaries, T_f: int, obstacles=()) -> "EpisodeLog":
        """From ``Executor.executed_log()`` and ``Executor.boundaries``."""
        b = list(boundaries)
        nan = np.full((T_f, 10), np.nan)
        kw = {k: np.asarray(executed[k], dtype=_COMMAND[k]) for k in _COMMAND if k in executed}
        kw["cmd"] = kw["cmd"].reshape(-1, 10)
        return cls(
            **kw,
            request_id=np.array([r.request_id for r in b], np.int64),
            obs_step=np.array([r.obs_step for r in b], np.int64),
            effect=np.array([r.effect_step for r in b], np.int64),
            delta=np.array([r.delta for r in b], np.int64),
            accepted=np.array([r.accepted for r in b], bool),
            committed=np.array([nan if r.committed is None else r.committed for r in b], np.float64).reshape(
                -1, T_f, 10
            ),
            new=np.array([r.new for r in b], np.float64).reshape(-1, T_f, 10),
            source=np.array([str(r.meta.get("source", "")) for r in b], dtype=str),
            trigger=np.array([str(r.meta.get("trigger", "")) for r in b], dtype=str),
            goal=np.array([r.goal for r in b], np.float64).reshape(-1, 3),
            refined=np.array([r.refined for r in b], bool),
            arrival=np.array([r.arrival_step_time for r in b], np.float64),
            latency_ms=np.array([[_ms(r.meta, k) for k in _LATENCIES] for r in b], np.float64).reshape(-1, 3),
            held=np.array([r.held for r in b], np.int64),
            obstacles=[_plain(o) for o in obstacles],
        )

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any]) -> "EpisodeLog":
        """From the on-disk arrays (an ``np.load`` result or a dict of them). ValueError naming
        the key for a missing required array, or a schema this build does not know."""
        schema = int(np.asarray(arrays["schema"])) if "schema" in arrays else 1
        if schema > SCHEMA_VERSION or schema < 1:
            raise ValueError(f"episode log: schema version {schema}; this build reads versions 1 to {SCHEMA_VERSION}")
        for k in _REQUIRED:
            if _key(k) not in arrays:
                raise ValueError(f"npz: missing array {_key(k)!r}")
        kw: dict[str, Any] = {}
        for name, dt in {**_COMMAND, **_BOUNDARY}.items():
            raw = arrays.get(_key(name))
            if raw is None:
                continue
            a = np.asarray(raw)
            kw[name] = a.astype(str) if dt is str else a.astype(dt, copy=False)
        obstacles = arrays.get("obstacles")
        kw["obstacles"] = _parse_obstacles(obstacles)
        return cls(**kw, schema=schema)

    # ------------------------------------------------------------------ files
    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {"schema": np.array(SCHEMA_VERSION)}
        for f in fields(self):
            if f.name in ("obstacles", "schema"):
                continue
            v = getattr(self, f.name)
            if v is not None:
                out[_key(f.name)] = np.asarray(v)
        out["obstacles"] = np.array(json.dumps(self.obstacles))
        return out

    def save(self, path) -> None:
        np.savez_compressed(Path(path), **self.to_arrays())

    @classmethod
    def load(cls, path) -> "EpisodeLog":
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"episode: no {p}")
        with np.load(p, allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files})

    # ------------------------------------------------------------------ views
    @property
    def n_commands(self) -> int:
        return int(self.cmd.shape[0])

    @property
    def n_boundaries(self) -> int:
        return int(self.accepted.size)


def as_episode_log(log: "EpisodeLog | Mapping[str, Any]") -> EpisodeLog:
    """``log`` itself, or the :class:`EpisodeLog` of on-disk arrays."""
    return log if isinstance(log, EpisodeLog) else EpisodeLog.from_arrays(log)


def episode_paths(run_dir, episode: int) -> tuple[Path, Path]:
    """(npz, json) of ``episode`` in ``run_dir``."""
    d = Path(run_dir)
    return d / f"episode_{int(episode):04d}.npz", d / f"episode_{int(episode):04d}.json"


def _ms(meta: Mapping[str, Any], key: str) -> float:
    try:
        return float(meta[key])
    except (KeyError, TypeError, ValueError):
        return float("nan")


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return o


def _parse_obstacles(raw: Any) -> list:
    if raw is None:
        return []
    if isinstance(raw, np.ndarray):
        raw = str(raw[()]) if raw.ndim == 0 else str(raw)
    if isinstance(raw, list):
        return raw
    obs = json.loads(raw) if raw else []
    if not isinstance(obs, list):
        raise ValueError("obstacles: expected a JSON list")
    return obs
