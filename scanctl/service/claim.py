"""What a daemon holds alone: its results folder (a lock file) and its scanner name (on Zenoh).

- The results folder: ``<results_dir>/daemon.lock``, locked with ``fcntl.flock`` (exclusive,
  non-blocking) for the daemon's life and holding its pid, host, scanner and endpoints as JSON.
  The kernel drops the lock when the process ends, however it ends (a SIGKILL included), so a
  stale file never blocks a restart; a second daemon on the folder is refused with the holder's
  pid and host, before it touches the job store (where it would fail the first one's jobs).
- The scanner name: before it serves, a daemon asks for the liveliness token
  ``scanctl/<s>/alive`` of another daemon of the same name that its session reaches (through a
  router, every daemon of the lab), and for that daemon's ``info`` (pid, host, endpoints); one
  that answers means the name is taken and the new daemon refuses to start, naming it. Two
  daemons started within the same instant may both see the name free; the check is for the
  daemon that comes second by more than a query's round trip.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from plant_sim.schema import ConfigError

__all__ = ["LOCK_NAME", "ResultsLock", "lock_results", "name_holder", "check_name_free"]

LOCK_NAME = "daemon.lock"


class ResultsLock:
    """An exclusive lock of a results folder, held until :meth:`release` (or the process ends)."""

    def __init__(self, path: Path, fd: int):
        self.path, self._fd = path, fd

    def release(self) -> None:
        """Give the folder up (the file stays; the lock is what counts)."""
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None


def lock_results(folder: Path, holder: dict[str, Any]) -> ResultsLock:
    """Lock ``folder`` for this daemon; :class:`ConfigError` (field ``daemon.results_dir``) naming
    the holder when another process has it.

    Parameters
    ----------
    folder : the results folder (made if missing).
    holder : what to write in the lock file besides the pid and host (scanner, endpoints).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        who = _read_holder(path)
        raise ConfigError("daemon.results_dir", f"{folder} is in use by another daemon ({_describe(who)}): "
                          "one daemon per results folder; stop it, or give this one another "
                          "--results") from None
    body = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(), **holder}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(body) + "\n").encode(), 0)
    return ResultsLock(path, fd)


def _read_holder(path: Path) -> dict[str, Any]:
    try:
        body = json.loads(path.read_text() or "{}")
        return body if isinstance(body, dict) else {}
    except (OSError, ValueError):
        return {}


def _describe(who: dict[str, Any]) -> str:
    if not who:
        return "pid unknown"
    where = ", ".join(who.get("connect") or who.get("listen") or [])
    parts = [f"scanner {who['scanner']}" if who.get("scanner") else None,
             f"pid {who.get('pid', '?')} on host {who.get('host', '?')}",
             f"at {where}" if where else None]
    return ", ".join(p for p in parts if p)


def name_holder(session, name: str, timeout_s: float = 1.0) -> dict[str, Any] | None:
    """The ``info`` of a live daemon already serving scanner ``name`` (``{}`` when its token is
    live but it does not answer), or ``None`` when none is."""
    replies = session.liveliness().get(f"scanctl/{name}/alive", timeout=timeout_s)
    tokens = [r for r in replies if r.ok is not None]
    if not tokens:
        return None
    for r in session.get(f"scanctl/{name}/info", timeout=timeout_s):
        if r.ok is not None:
            try:
                body = json.loads(r.ok.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(body, dict):
                return body
    return {}


def check_name_free(session, name: str, timeout_s: float = 1.0) -> None:
    """:class:`ConfigError` (field ``scanner.name``) naming the daemon that already serves ``name``."""
    who = name_holder(session, name, timeout_s)
    if who is not None:
        raise ConfigError("scanner.name", f"scanner {name} is served already by another daemon "
                          f"({_describe(who)}): one daemon per scanner name; stop it, or name this "
                          "scanner otherwise")
