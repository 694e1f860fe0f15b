#!/usr/bin/env python3
"""Write the Zenoh router's access-control config (JSON5) for a list of robot ids.

    python scripts/acl_config.py > config/zenoh/acl_router.json5   # the shipped file (robot id *)
    python scripts/acl_config.py r1 r2 -o acl_fleet.json5          # one set of users and rules per robot

config/zenoh/acl_router.json5 is this script's output for ``*``, and tests/deploy/test_acl.py
checks that the two agree: change the tables below, then regenerate the file.

Zenoh binds ACL rules to user names, and a rule's key expressions cannot depend on the user that
sent a message. So the ``*`` rules (``lago/*/...``) let each user act on every robot id. With
explicit robot ids, every user is ``<service>@<robot_id>`` (``inference@r1``, ``operator@r2``)
and its rules name ``lago/<robot_id>/...`` only: a robot's services can neither publish nor read
another robot's topics. Give each service its user with ``LAGO_ZENOH__USRPWD__USER`` /
``LAGO_ZENOH__USRPWD__PASSWORD``, and list every user in the password dictionary.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import textwrap
from pathlib import Path
from typing import Sequence

#: the services run by common/service.py: each publishes telemetry/<service> and holds the
#: liveliness token alive/<service>
SERVICES: tuple[str, ...] = ("robot_sim", "inference", "planner", "refiner")
#: the read-only monitor (`lago status`)
MONITOR = "status"
#: a person's tool (`lago clear-fault`), not a service
OPERATOR = "operator"
USERS: tuple[str, ...] = (*SERVICES, MONITOR, OPERATOR)
#: restarts the robot: one sender (operator), one receiver (robot_sim)
CLEAR_FAULT = "control/clear_fault"
#: every topic (lago/<robot>/<topic>) but telemetry/<service>
TOPICS: tuple[str, ...] = (
    "policy/request",
    "chunk/policy",
    "chunk/planned",
    "chunk/exec",
    "exec/state",
    "scene",
    "episode",
    "fault",
    CLEAR_FAULT,
)
#: who publishes what, besides each service's telemetry/<service> (the services' publishers)
OUTPUTS: dict[str, tuple[str, ...]] = {
    "robot_sim": ("policy/request", "exec/state", "scene", "episode", "fault"),
    "inference": ("chunk/policy",),
    "planner": ("chunk/planned",),
    "refiner": ("chunk/exec",),
    MONITOR: (),
    OPERATOR: (CLEAR_FAULT,),
}
#: what the router delivers to whom
READS: dict[str, tuple[str, ...]] = {
    **{u: tuple(t for t in TOPICS if t != CLEAR_FAULT) + ("telemetry/*",) for u in (*SERVICES, MONITOR)},
    "robot_sim": TOPICS + ("telemetry/*",),
    OPERATOR: ("fault",),
}
#: who may watch (subscribe to) and query the liveliness tokens alive/*
WATCHERS: tuple[str, ...] = (*SERVICES, MONITOR)

_ROBOT = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")  # common/keys.py's identifier rule


def publishes(user: str) -> tuple[str, ...]:
    return OUTPUTS[user] + ((f"telemetry/{user}",) if user in SERVICES else ())


def user_name(user: str, robot: str) -> str:
    """The Zenoh user name of a LAGO user for ``robot`` (``*``: the plain name)."""
    return user if robot == "*" else f"{user}@{robot}"


def _check(robots: Sequence[str]) -> list[str]:
    robots = list(dict.fromkeys(robots))
    if not robots:
        raise ValueError("no robot id")
    for r in robots:
        if r != "*" and not _ROBOT.match(r):
            raise ValueError(f"robot id {r!r} must be '*' or 1-64 characters of [A-Za-z0-9_.-]")
    if "*" in robots and len(robots) > 1:
        raise ValueError("'*' already covers every robot id")
    return robots


def _rule(rid: str, flows: Sequence[str], messages: Sequence[str], keys: Sequence[str], note: str) -> dict:
    return {"id": rid, "flows": list(flows), "messages": list(messages), "key_exprs": list(keys), "note": note}


def build(robots: Sequence[str] = ("*",)) -> dict:
    """The ``access_control`` rules, subjects and policies for ``robots`` (rules carry a ``note``)."""
    robots = _check(robots)
    # a client sends a put only once it knows of a matching subscriber: announcing every LAGO
    # subscription to every user lets even a denied put reach the router, whose check drops it
    rules = [
        _rule(
            "see_subscribers",
            ["egress"],
            ["declare_subscriber"],
            ["lago/*/**"],
            "every user learns which keys have subscribers, so its puts reach the router's check",
        )
    ]
    subjects = [{"id": "lago_users", "usernames": [user_name(u, r) for r in robots for u in USERS]}]
    policies = [{"rules": ["see_subscribers"], "subjects": ["lago_users"]}]
    for robot in robots:
        p, tag = f"lago/{robot}", "" if robot == "*" else f"{robot}:"
        here = f" ({robot})" if tag else ""

        def key(topic: str) -> str:
            return f"{p}/{topic}"

        # reading: a subscriber may be declared anywhere under lago/<robot>; what the router
        # delivers to it is the egress put rule of each user below
        rules += [
            _rule(
                f"{tag}declare_subscriber",
                ["ingress"],
                ["declare_subscriber"],
                [key("**")],
                f"subscribe{here}: what a subscriber receives is up to the deliver rules",
            ),
            _rule(
                f"{tag}watch_liveliness",
                ["ingress"],
                ["declare_liveliness_subscriber", "liveliness_query"],
                [key("alive/*")],
                f"watch and query which services are alive{here}",
            ),
            _rule(
                f"{tag}deliver_liveliness",
                ["egress"],
                ["liveliness_token"],
                [key("alive/*")],
                f"the router passes the (accepted) tokens on to the watchers{here}",
            ),
        ]
        subjects.append({"id": f"{tag}watchers", "usernames": [user_name(u, robot) for u in WATCHERS]})
        policies.append(
            {
                "rules": [f"{tag}declare_subscriber", f"{tag}watch_liveliness", f"{tag}deliver_liveliness"],
                "subjects": [f"{tag}watchers"],
            }
        )
        for user in USERS:
            own = []
            if publishes(user):
                rules.append(
                    _rule(
                        f"{tag}{user}_publish",
                        ["ingress"],
                        ["put"],
                        [key(t) for t in publishes(user)],
                        f"{user} publishes{here}",
                    )
                )
                own.append(f"{tag}{user}_publish")
            if user in SERVICES:
                rules.append(
                    _rule(
                        f"{tag}{user}_token",
                        ["ingress"],
                        ["liveliness_token"],
                        [key(f"alive/{user}")],
                        f"{user}'s own liveliness token, no other{here}",
                    )
                )
                own.append(f"{tag}{user}_token")
            if user == OPERATOR:  # the services may subscribe anywhere (above); the operator only here
                rules.append(
                    _rule(
                        f"{tag}{user}_subscribe",
                        ["ingress"],
                        ["declare_subscriber"],
                        [key(t) for t in READS[user]],
                        f"{user} subscribes{here}",
                    )
                )
                own.append(f"{tag}{user}_subscribe")
            rules.append(
                _rule(
                    f"{tag}{user}_deliver",
                    ["egress"],
                    ["put"],
                    [key(t) for t in READS[user]],
                    f"the router delivers to {user}{here}",
                )
            )
            own.append(f"{tag}{user}_deliver")
            subjects.append({"id": f"{tag}{user}", "usernames": [user_name(user, robot)]})
            policies.append({"rules": own, "subjects": [f"{tag}{user}"]})
    return {"rules": rules, "subjects": subjects, "policies": policies}


def _table() -> list[str]:
    everything = set(READS["robot_sim"])
    out = []
    for u in USERS:
        reads = set(READS[u])
        if reads == everything:
            read = "every topic"
        elif reads == everything - {CLEAR_FAULT}:
            read = f"every topic but {CLEAR_FAULT}"
        else:
            read = ", ".join(READS[u]) + " only"
        text = (
            f"publishes {', '.join(publishes(u)) or 'nothing'}; "
            f"{f'token alive/{u}' if u in SERVICES else 'no token'}; receives {read}"
            f"{'' if u in WATCHERS else '; no liveliness'}"
        )
        out += textwrap.wrap(text, 96, initial_indent=f"//   {u:<10} ", subsequent_indent="//" + " " * 14)
    return out


def header(robots: Sequence[str]) -> str:
    robots = _check(robots)
    if robots == ["*"]:
        scope = [
            "// Robot ids: these rules match every robot id (lago/*/...), so each user may act on any robot.",
            "// Zenoh cannot tie a rule's key to the sender's user. To keep robots apart, give each robot's",
            "// services their own user names and rules:",
            "//   python scripts/acl_config.py r1 r2 -o acl_fleet.json5",
            "// writes users <service>@<robot_id> (inference@r1, ...) with rules on lago/<robot_id>/... only.",
        ]
    else:
        scope = [
            f"// Robot ids: {', '.join(robots)}. Users are <service>@<robot_id> (inference@{robots[0]}, ...), and",
            "// each one's rules name lago/<robot_id>/... only: no user may publish, receive or declare a",
            "// token on another robot's keys (it only learns which of them have subscribers).",
        ]
    lines = [
        "// Router config with access control: least privilege, default deny. Written by",
        f"// scripts/acl_config.py{'' if robots == ['*'] else ' ' + ' '.join(robots)}; change the script's tables and "
        "regenerate, do not edit by hand.",
        "//",
        "// Identity = the Zenoh user name (user/password authentication; the dictionary file lists one",
        '// "user:password" per line, see scripts/make_certs.sh). Every service connects as its own user,',
        "// e.g. through the service's env in the stack file: LAGO_ZENOH__USRPWD__USER /",
        '// LAGO_ZENOH__USRPWD__PASSWORD. `lago status` connects as "status", `lago clear-fault` as',
        '// "operator". A client without valid credentials cannot open a session at all.',
        "//",
        "// Policy (topics are lago/<robot>/<topic>; anything not listed is dropped at the router):",
        *_table(),
        "// The four services and status may also watch and query the liveliness tokens (alive/*). Each",
        "// service may declare only its own token, so no user can make another service look alive",
        "// or come back. The router tells every user which keys have subscribers (a client sends a put",
        "// only when one matches), so every put meets the router's check. A denied put or token is",
        "// dropped at the router: no one sees it, and its sender gets no error.",
        "//",
        *scope,
        "//",
        f"// Use with:  lago router --config STACK --zenoh-config "
        f"{'config/zenoh/acl_router.json5' if robots == ['*'] else 'THIS_FILE'}",
        "// Combine with TLS by adding the transport/link/tls keys of router_mtls.json5 here (one file:",
        "// the router applies a single zenoh config file), or set them in the stack file's zenoh.tls.",
    ]
    return "\n".join(lines) + "\n"


def _wrapped(start: str, items: list[str], end: str, width: int = 100) -> list[str]:
    """``start`` + comma-separated ``items`` + ``end``, continued on lines under the first item."""
    lines, cur = [], start
    for i, item in enumerate(items):
        piece = item + (", " if i < len(items) - 1 else end)
        if len(cur) + len(piece.rstrip()) > width and cur.strip() != start.strip():
            lines.append(cur.rstrip())
            cur = " " * len(start)
        cur += piece
    lines.append(cur.rstrip())
    return lines


def render(robots: Sequence[str] = ("*",), dictionary_file: str = "certs/usrpwd.txt") -> str:
    """The whole router config file, as JSON5 text."""
    acl = build(robots)
    j = json.dumps
    out = [
        header(robots).rstrip("\n"),
        "{",
        "  transport: {",
        "    auth: {",
        "      usrpwd: {",
        f"        dictionary_file: {j(dictionary_file)},",
        "      },",
        "    },",
        "  },",
        "  access_control: {",
        "    enabled: true,",
        '    default_permission: "deny",',
        "    rules: [",
    ]
    for r in acl["rules"]:
        out += textwrap.wrap(r["note"], 96, initial_indent="      // ", subsequent_indent="      // ")
        out += [
            f'      {{ id: {j(r["id"])}, permission: "allow", flows: {j(r["flows"])},',
            f"        messages: {j(r['messages'])},",
            *_wrapped("        key_exprs: [", [j(k) for k in r["key_exprs"]], "] },"),
        ]
    out += ["    ],", "    subjects: ["]
    for sub in acl["subjects"]:
        out += _wrapped(f"      {{ id: {j(sub['id'])}, usernames: [", [j(u) for u in sub["usernames"]], "] },")
    out += ["    ],", "    policies: ["]
    for pol in acl["policies"]:
        out += _wrapped(f"      {{ subjects: {j(pol['subjects'])}, rules: [", [j(r) for r in pol["rules"]], "] },")
    out += ["    ],", "  },", "}", ""]
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Write the Zenoh router's ACL config for the given robot ids.")
    ap.add_argument(
        "robots", nargs="*", default=["*"], help="robot ids (default: *, every robot id with the plain user names)"
    )
    ap.add_argument("-o", "--out", help="write here (default: stdout)")
    ap.add_argument("--dictionary-file", default="certs/usrpwd.txt", help="the user/password dictionary's path")
    args = ap.parse_args(argv)
    try:
        text = render(args.robots, args.dictionary_file)
    except ValueError as exc:
        ap.error(str(exc))
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
