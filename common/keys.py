"""Zenoh key expressions of the system: ``lago/<robot_id>/<topic>`` (DESIGN §4).

One key chunk per identifier, so ``*`` matches one robot id or service; ids that could contain a
``/`` or a wildcard are refused instead of being silently mangled.

Two kinds of key: a concrete key (:func:`topic_key`: what is published on; no wildcard allowed)
and a subscription pattern (:func:`topic_pattern`: whole-chunk wildcards ``*`` and ``**`` only,
every other chunk an identifier), so a wildcard can never slip into a published key.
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


WILDCARDS = ("*", "**")


def topic_pattern(robot_id: str, pattern: str) -> str:
    """Key expression matching topics, e.g. ``topic_pattern("r1", "telemetry/*")``.

    ``robot_id`` is an id or ``*``; each ``/``-separated chunk of ``pattern`` is ``*`` (one chunk),
    ``**`` (any number of chunks) or an identifier. Partial wildcards (``tele*``), Zenoh's ``$*``
    and ``?``/``#`` are refused, so the pattern means what it reads as.
    """
    if robot_id != "*":
        check_id("robot id", robot_id)
    chunks = (pattern or "").split("/")
    for c in chunks:
        if c not in WILDCARDS and not _ID.match(c):
            raise ValueError(
                f"bad topic pattern {pattern!r}: chunk {c!r} must be '*', '**' or 1-64 characters of [A-Za-z0-9_.-]"
            )
    if any(a == b == "**" for a, b in zip(chunks, chunks[1:])):
        raise ValueError(f"bad topic pattern {pattern!r}: '**/**' is not a canonical key expression")
    return f"{PREFIX}/{robot_id}/{pattern}"


def telemetry_pattern(robot_id: str) -> str:
    """Every service's telemetry topic of one robot (or of every robot, ``"*"``)."""
    return topic_pattern(robot_id, "telemetry/*")


def telemetry_key(robot_id: str, service: str) -> str:
    return topic_key(robot_id, f"telemetry/{check_id('service', service)}")


def alive_key(robot_id: str, service: str) -> str:
    """Liveliness token of one service."""
    return topic_key(robot_id, f"alive/{check_id('service', service)}")


def alive_pattern(robot_id: str = "*") -> str:
    """Every liveliness token of one robot (or of every robot, ``"*"``)."""
    return topic_pattern(robot_id, "alive/*")


def service_of_alive_key(key: str) -> tuple[str, str]:
    """(robot_id, service) of a liveliness key."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[1], parts[3]
