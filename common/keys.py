"""Zenoh key expressions of the system: ``lago/<robot_id>/<topic>`` (DESIGN §4).

One key chunk per identifier, so ``*`` matches one robot id or service; ids that could contain a
``/`` or a wildcard are refused instead of being silently mangled.
"""

from __future__ import annotations

import re

PREFIX = "lago"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_id(kind: str, value: str) -> str:
    if not _ID.match(value or ""):
        raise ValueError(f"{kind} {value!r} must be 1-64 characters of [A-Za-z0-9_.-]")
    return value


def topic_key(robot_id: str, topic: str) -> str:
    """Key of a topic, e.g. ``topic_key("r1", "chunk/policy") == "lago/r1/chunk/policy"``."""
    check_id("robot id", robot_id)
    if not topic or any(c in topic for c in "*$?#") or topic.startswith("/") or topic.endswith("/"):
        raise ValueError(f"bad topic name {topic!r}")
    return f"{PREFIX}/{robot_id}/{topic}"


def telemetry_key(robot_id: str, service: str) -> str:
    return topic_key(robot_id, f"telemetry/{check_id('service', service)}")


def alive_key(robot_id: str, service: str) -> str:
    """Liveliness token of one service."""
    return topic_key(robot_id, f"alive/{check_id('service', service)}")


def alive_pattern(robot_id: str = "*") -> str:
    return f"{PREFIX}/{robot_id}/alive/*"


def service_of_alive_key(key: str) -> tuple[str, str]:
    """(robot_id, service) of a liveliness key."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[1], parts[3]
