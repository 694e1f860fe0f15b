"""The driver-fault latch of a non-simulated robot, persisted in a file (docs/HARDWARE.md).

The file holds either ``{"state": "running", "episode": N, ...}`` while an episode runs (a process
that dies then leaves the robot latched when restarted) or ``{"state": "fault", "call", "kind",
"episode", "reason"}`` once a fault is latched. Only an operator's ``ClearFault`` (or deleting the
file with robot_sim stopped) clears it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from common.messages import FaultStatus


class FaultLatch:
    """The latch and its file. ``latched`` is the fault an operator must clear, or None."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.latched: dict | None = None

    def restore(self) -> dict | None:
        """At start-up: the latch a previous process left (a fault, or an episode it died in)."""
        if self.path.exists():
            self.latched = self.read()
        return self.latched

    def read(self) -> dict:
        """The file's fault; a ``running`` marker reads as the process having died mid-episode."""
        try:
            rec = json.loads(self.path.read_text())
        except (OSError, ValueError) as exc:
            rec = {"state": "fault", "reason": f"unreadable fault file {self.path}: {exc}"}
        if rec.get("state") == "running":
            ep = int(rec.get("episode", -1))
            rec = {
                "state": "fault",
                "call": None,
                "kind": "exited",
                "episode": ep,
                "reason": f"robot_sim exited during episode {ep} without a controlled stop",
            }
        rec.setdefault("reason", "driver fault")
        return rec

    def _write(self, rec: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec))
        os.replace(tmp, self.path)  # never a half-written latch

    def mark_running(self, episode: int) -> None:
        self._write({"state": "running", "episode": int(episode), "pid": os.getpid()})

    def ended_cleanly(self) -> None:
        """An episode ended without a fault: no longer running."""
        self._remove()

    def latch(self, rec: dict) -> None:
        self._write(rec)
        self.latched = rec

    def clear(self) -> None:
        self.latched = None
        self._remove()

    def _remove(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    def status(self) -> FaultStatus:
        f = self.latched
        if f is None:
            return FaultStatus(latched=False)
        return FaultStatus(
            latched=True,
            call=f.get("call"),
            kind=f.get("kind"),
            reason=str(f.get("reason", ""))[:300],
            episode=max(int(f.get("episode", -1)), -1),
        )
