"""``lago router``: a Zenoh router as a Python session in router mode (no zenohd needed)."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Sequence

from common.config import load_config
from common.service import setup_logging
from common.transport import open_session

log = logging.getLogger("lago.router")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="lago router", description="Run a Zenoh router (router-mode session) until Ctrl-C."
    )
    p.add_argument("--config", help="stack config file; the router section gives listen endpoints")
    p.add_argument("--listen", action="append", help="listen endpoint, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--zenoh-config", help="a zenoh JSON5 config file (TLS, ACL) applied first")
    args = p.parse_args(argv)
    setup_logging("router")
    cfg = load_config(args.config)
    listen = args.listen or cfg.router.listen
    zc = cfg.zenoh.model_copy(
        update={
            "config_file": args.zenoh_config or cfg.router.config_file,
            "connect": [],
            "usrpwd": cfg.zenoh.usrpwd.model_copy(update={"user": None, "password": None}),
        }
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(zc, mode="router", listen=listen, connect=[])
    try:
        log.info("router listening on %s (zid %s)", ", ".join(listen), session.zid())
        stop.wait()
    finally:
        session.close()
    log.info("router stopped")
    return 0
