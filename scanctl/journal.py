"""The daemon's journal: every accepted job and every state change, one JSON line each.

Lines are appended (and, when ``durable``, fsynced) before the change is announced, so after a
crash a restarted daemon knows every job it had accepted: a killed daemon's writes are already
in the kernel; fsync also covers a power loss, at ~0.2 ms a line here. A torn last line
(killed mid-write) is ignored.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

TERMINAL = ("done", "failed", "cancelled")


class Journal:
    def __init__(self, path: Path, durable: bool = True):
        self.path = Path(path)
        self.durable = durable  # fsync every line (survives power loss, not only a killed daemon)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - held for the daemon's life

    def append(self, entry: dict[str, Any], sync: bool = True) -> None:
        """Write one line; it is in the kernel when this returns (a killed daemon keeps it).

        ``sync=False`` leaves the fsync to a following :meth:`sync` (the daemon acknowledges a
        submission first and syncs right after, off the client's round trip).
        """
        self._fh.write(json.dumps(entry, sort_keys=True) + "\n")
        self._fh.flush()
        if sync:
            self.sync()

    def sync(self) -> None:
        if self.durable:
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()

    @staticmethod
    def replay(path: Path) -> dict[str, dict[str, Any]]:
        """The last known record of every job, in submission order."""
        jobs: dict[str, dict[str, Any]] = {}
        if not Path(path).exists():
            return jobs
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                try:
                    e = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line torn by a kill mid-write
                jid = e.get("job_id")
                if not isinstance(jid, str):
                    continue
                rec = jobs.setdefault(jid, {})
                rec.update(e)
        return jobs
