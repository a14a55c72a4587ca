"""The daemon's journal: every accepted job, state change and progress step, one JSON line each.

A line is written to the kernel when :meth:`Journal.append` returns, so a killed daemon keeps it
(a restarted daemon knows every job it had accepted). The fsync that also covers a power loss
(~0.2 ms a line here, often more on a busy disk) is a group commit: a thread fsyncs whatever has
been written since its last fsync, right away, so one fsync covers every line appended while the
previous one ran. A caller that must not go on before its line is durable waits for it
(:meth:`Journal.wait`); ``then`` callbacks run on the commit thread once their line is durable,
in line order. :meth:`Journal.close` (the daemon's shutdown) syncs everything first. A torn last
line (killed mid-write) is ignored by :meth:`Journal.replay`.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["TERMINAL", "Journal"]

TERMINAL = ("done", "failed", "cancelled")


def _report(msg: str) -> None:
    log.error("journal: %s", msg)


_ENCODE = json.JSONEncoder(sort_keys=True).encode  # as json.dumps(entry, sort_keys=True)


def _last_byte(path: Path) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1)


class Journal:
    """An append-only JSON-lines file with a group-committing fsync thread.

    Parameters
    ----------
    path : the journal file (created, with its folder, if missing).
    durable : fsync the lines (survives a power loss, not only a killed daemon).
    on_error : called with a message when an fsync or a ``then`` callback fails (default: log it).
    fsync : the function that makes a file descriptor's writes durable (default :func:`os.fsync`;
        tests pass one that blocks until released, to check what happens before and after it).
    """

    def __init__(self, path: Path, durable: bool = True, on_error: Callable[[str], None] | None = None,
                 fsync: Callable[[int], None] | None = None):
        self.path = Path(path)
        self.durable = durable  # fsync every line (survives power loss, not only a killed daemon)
        self.on_error = on_error or _report
        self._fsync = fsync or os.fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # one write(2) per line on an O_APPEND descriptor, held for the daemon's life
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        if os.fstat(self._fd).st_size and _last_byte(self.path) != b"\n":
            self._write(b"\n")  # end a line torn by a kill, or the next line would be lost with it
        self._cv = threading.Condition()
        self._written = 0  # lines written to the kernel
        self._synced = 0  # lines fsynced (and their ``then`` called)
        self._then: collections.deque[tuple[int, Callable[[], Any]]] = collections.deque()
        self._closed = False
        self._thread = threading.Thread(target=self._commit_loop, name="journal-sync", daemon=True)
        self._thread.start()

    def append(self, entry: dict[str, Any], sync: bool = True, then: Callable[[], Any] | None = None) -> int:
        """Write one line; it is in the kernel when this returns (a killed daemon keeps it).

        The commit thread fsyncs it right after; ``sync`` waits for that, ``sync=False`` does not
        (the daemon acknowledges a submission without waiting for the disk). ``then()`` runs on
        the commit thread once the line is durable, after the ``then`` of every earlier line.
        Returns the line's number, for :meth:`wait`.

        Parameters
        ----------
        entry : the line, a JSON-able mapping.
        sync : wait until the line is fsynced.
        then : called on the commit thread once the line is durable.
        """
        line = (_ENCODE(entry) + "\n").encode()
        with self._cv:
            if self._closed:
                raise ValueError(f"journal {self.path} is closed")
            self._write(line)
            self._written += 1
            n = self._written
            if then is not None:
                self._then.append((n, then))
            self._cv.notify_all()
        if sync:
            self.wait(n)
        return n

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def wait(self, n: int | None = None) -> None:
        """Until line ``n`` (default: every line written so far) is fsynced and its ``then`` done.

        Parameters
        ----------
        n : a line number from :meth:`append`.
        """
        if threading.current_thread() is self._thread:
            raise RuntimeError("Journal.wait from a `then` callback would wait for itself")
        with self._cv:
            target = self._written if n is None else n
            while self._synced < target:
                self._cv.wait()

    def sync(self) -> None:
        """Every line written so far is fsynced when this returns."""
        self.wait()

    @property
    def synced(self) -> int:
        """Number of lines known to be fsynced."""
        return self._synced

    def _commit_loop(self) -> None:
        while True:
            with self._cv:
                while self._synced == self._written and not self._closed:
                    self._cv.wait()
                if self._synced == self._written:
                    return  # closed, and nothing left to sync
                target = self._written
                due = []
                while self._then and self._then[0][0] <= target:
                    due.append(self._then.popleft()[1])
            if self.durable:
                try:
                    self._fsync(self._fd)
                except OSError as exc:  # the lines are in the kernel; nothing better to do than say so
                    self.on_error(f"fsync of {self.path} failed: {exc}")
            for f in due:
                try:
                    f()
                except Exception as exc:  # noqa: BLE001 - one callback must not stop the commits
                    self.on_error(f"callback after a commit failed: {exc!r}")
            with self._cv:
                self._synced = target
                self._cv.notify_all()

    def close(self) -> None:
        """Sync every line written, stop the commit thread, close the file."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        self._thread.join()
        os.close(self._fd)

    @staticmethod
    def replay(path: Path) -> dict[str, dict[str, Any]]:
        """The last known record of every job, in submission order.

        Parameters
        ----------
        path : the journal file (missing: no jobs).
        """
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
