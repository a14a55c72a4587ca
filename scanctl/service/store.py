"""The daemon's job store: every job, state change and metric as rows of a SQLite file.

``<results_dir>/jobs.db`` (stdlib :mod:`sqlite3`, WAL mode) holds three tables that people query
with ``sqlite3 results/jobs.db "select …"``:

- ``jobs``: one row per job, in submission order (``seq``): ``job_id``, ``scanner``, ``state``,
  ``progress``, ``error``, ``field``, the times ``submitted_at`` / ``started_at`` /
  ``finished_at`` (Unix seconds), ``result`` (its folder), ``job`` and ``metrics`` (JSON), and
  ``rms_x_m`` / ``rms_y_m`` (the RMS tracking error, m) for quick queries, and ``submitted_by``
  / ``cancelled_by`` (the user a lab's router proved, see :mod:`scanctl.service.attribution`;
  ``NULL``: not known);
- ``changes``: one row per state change (``job_id``, ``at``, ``state``, ``progress``, ``error``,
  ``field``);
- ``metrics``: one row per numeric metric of a finished job (``job_id``, ``name`` as a dotted
  path such as ``rms_error_m.x``, ``value``).

Durability, as the journal it replaces: a change is committed to SQLite's write-ahead log when
:meth:`Store.append` returns, i.e. in the kernel (a killed daemon keeps it; the writer runs with
``synchronous=NORMAL``, which writes the WAL but does not fsync it). The fsync that also covers a
power loss is a group commit on the store's own thread: one ``fsync`` of the WAL covers every
commit made while the previous one ran, which is what ``synchronous=FULL`` would do per commit,
off the client's round trip. ``then`` callbacks run on that thread once their commit is durable,
in commit order; :meth:`Store.wait` waits for it. Checkpoints (WAL → database file) run on the
same thread on a second connection with ``synchronous=FULL``, so a commit never pays for one.
SQLite's own recovery makes a write torn by a kill harmless: a commit is whole or absent, and
none that returned is lost.

A results folder holding only a ``journal.jsonl`` (the format before this store) is imported
into a new ``jobs.db`` once, built aside and renamed into place, so an import cut short is
simply done again; the journal itself is left as it was.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from plant_sim.schema import ConfigError

log = logging.getLogger(__name__)

__all__ = ["TERMINAL", "Store", "read_journal", "metric_rows"]

TERMINAL = ("done", "failed", "cancelled")

# record keys kept in their own column (the rest of a record goes to the ``extra`` JSON column)
_COLUMNS = ("state", "progress", "error", "field", "submitted_at", "started_at", "first_tick_at",
            "finished_at", "result", "job", "metrics", "submitted_by", "cancelled_by")
_JSON_COLUMNS = ("job", "metrics")
_CHECKPOINT_EVERY = 256  # commits between two passive checkpoints on the commit thread

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY,
    job_id TEXT NOT NULL UNIQUE,
    scanner TEXT,
    state TEXT,
    progress REAL,
    error TEXT,
    field TEXT,
    submitted_at REAL,
    started_at REAL,
    first_tick_at REAL,
    finished_at REAL,
    result TEXT,
    job TEXT,
    metrics TEXT,
    rms_x_m REAL,
    rms_y_m REAL,
    extra TEXT,
    updated_at REAL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state);
CREATE INDEX IF NOT EXISTS jobs_submitted ON jobs(submitted_at);
CREATE TABLE IF NOT EXISTS changes (
    id INTEGER PRIMARY KEY,
    job_id TEXT NOT NULL,
    at REAL NOT NULL,
    state TEXT,
    progress REAL,
    error TEXT,
    field TEXT
);
CREATE INDEX IF NOT EXISTS changes_job ON changes(job_id);
CREATE INDEX IF NOT EXISTS changes_at ON changes(at);
CREATE TABLE IF NOT EXISTS metrics (
    job_id TEXT NOT NULL,
    name TEXT NOT NULL,
    value REAL,
    PRIMARY KEY (job_id, name)
);
"""


# who submitted and who cancelled a job (scanctl.service.attribution): added to stores made before
_IDENTITY_COLUMNS = ("submitted_by", "cancelled_by")


def _migrate_identity(db: sqlite3.Connection) -> None:
    """Add the identity columns to a ``jobs`` table that lacks them (a store made before them);
    a store that has them is left as it is. Its old rows read ``NULL``: nobody recorded."""
    have = {row[1] for row in db.execute("PRAGMA table_info(jobs)")}
    for col in _IDENTITY_COLUMNS:
        if col not in have:
            db.execute(f"ALTER TABLE jobs ADD COLUMN {col} TEXT")


def _report(msg: str) -> None:
    log.error("store: %s", msg)


def metric_rows(metrics: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, float]]:
    """``(dotted name, value)`` of every number in a (nested) metrics dict; booleans count as 0/1.

    Parameters
    ----------
    metrics : a job's metrics summary.
    prefix : the dotted path of ``metrics`` itself.
    """
    for k, v in metrics.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from metric_rows(v, name + ".")
        elif isinstance(v, bool | int | float):
            yield name, float(v)


def read_journal(path: Path) -> dict[str, dict[str, Any]]:
    """The last known record of every job of an old ``journal.jsonl``, in submission order; a line
    torn by a kill is skipped.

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
                continue
            jid = e.get("job_id") if isinstance(e, dict) else None
            if isinstance(jid, str):
                jobs.setdefault(jid, {}).update(e)
    return jobs


def _connect(path: Path, synchronous: str) -> sqlite3.Connection:
    conn = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False, timeout=30.0)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute(f"PRAGMA synchronous={synchronous}")
    return conn


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Store:
    """A SQLite job store with a group-committing fsync thread.

    Parameters
    ----------
    path : the database file (created, with its folder, if missing).
    scanner : the scanner name written on each new job's row.
    legacy_journal : an old ``journal.jsonl`` imported when ``path`` does not exist yet.
    durable : fsync the commits (survives a power loss, not only a killed daemon).
    on_error : called with a message when an fsync, a checkpoint or a ``then`` callback fails
        (default: log it).
    fsync : the function that makes a file descriptor's writes durable (default :func:`os.fsync`;
        tests pass one that blocks until released, to check what happens before and after it).

    A file that is not a SQLite database raises :class:`ConfigError` (field
    ``daemon.results_dir``) and is left untouched.
    """

    def __init__(self, path: Path, scanner: str | None = None, legacy_journal: Path | None = None,
                 durable: bool = True, on_error: Callable[[str], None] | None = None,
                 fsync: Callable[[int], None] | None = None):
        self.path = Path(path)
        self.scanner = scanner
        self.durable = durable
        self.on_error = on_error or _report
        self._fsync = fsync or os.fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.imported = 0
        if not self.path.exists() and legacy_journal is not None and Path(legacy_journal).exists():
            self.imported = self._import(Path(legacy_journal))
        try:
            self._db = _connect(self.path, "NORMAL")
            self._db.execute("PRAGMA wal_autocheckpoint=0")  # checkpoints run on the commit thread
            self._db.executescript(_SCHEMA)
            _migrate_identity(self._db)
        except sqlite3.DatabaseError as exc:  # not a database, or not ours: left as it is
            raise ConfigError("daemon.results_dir", f"{self.path} is not a usable job store ({exc}); "
                              "move it aside, or choose another results folder") from exc
        self._wal_path = Path(f"{self.path}-wal")
        self._wal_fd = os.open(self._wal_path, os.O_RDONLY)  # exists once the schema is written
        self._ckpt = _connect(self.path, "FULL")
        self._cv = threading.Condition()
        self._written = 0  # commits made
        self._synced = 0  # commits fsynced (and their ``then`` called)
        self._then: collections.deque[tuple[int, Callable[[], Any]]] = collections.deque()
        self._closed = False
        self._thread = threading.Thread(target=self._commit_loop, name="store-sync", daemon=True)
        self._thread.start()

    # ----- writing -------------------------------------------------------------------------

    def append(self, entry: dict[str, Any], sync: bool = True, then: Callable[[], Any] | None = None) -> int:
        """Commit one change of a job (``entry["job_id"]``); committed when this returns.

        The keys of ``entry`` update the job's row (a new ``job_id`` makes a new row, in
        submission order); a ``state`` adds a ``changes`` row, ``metrics`` their ``metrics``
        rows. The commit thread fsyncs it right after; ``sync`` waits for that, ``sync=False``
        does not (the daemon acknowledges a submission without waiting for the disk).
        ``then()`` runs on the commit thread once the commit is durable, after the ``then`` of
        every earlier commit. Returns the commit's number, for :meth:`wait`.

        Parameters
        ----------
        entry : the change, a JSON-able mapping with a ``job_id``.
        sync : wait until the commit is fsynced.
        then : called on the commit thread once the commit is durable.
        """
        jid = entry["job_id"]
        with self._cv:
            if self._closed:
                raise ValueError(f"store {self.path} is closed")
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._write(self._db, jid, entry, time.time())
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")
            self._written += 1
            n = self._written
            if then is not None:
                self._then.append((n, then))
            self._cv.notify_all()
        if sync:
            self.wait(n)
        return n

    def _write(self, db: sqlite3.Connection, jid: str, entry: dict[str, Any], now: float) -> None:
        cols = [k for k in _COLUMNS if k in entry]
        vals = [json.dumps(entry[k]) if k in _JSON_COLUMNS and entry[k] is not None else entry[k]
                for k in cols]
        extra = {k: v for k, v in entry.items() if k not in _COLUMNS and k != "job_id"}
        rms = (entry.get("metrics") or {}).get("rms_error_m") or {}
        if "metrics" in entry:
            cols += ["rms_x_m", "rms_y_m"]
            vals += [rms.get("x"), rms.get("y")]
        names = ["job_id", "scanner", "updated_at", *cols, "extra"]
        sets = ", ".join(f"{c}=excluded.{c}" for c in ["updated_at", *cols])
        sets += ", extra=CASE WHEN excluded.extra IS NULL THEN jobs.extra " \
                "ELSE json_patch(coalesce(jobs.extra, '{}'), excluded.extra) END"
        db.execute(f"INSERT INTO jobs ({', '.join(names)}) VALUES ({', '.join('?' * len(names))}) "
                   f"ON CONFLICT(job_id) DO UPDATE SET {sets}",
                   [jid, self.scanner, now, *vals, json.dumps(extra) if extra else None])
        if "state" in entry:
            db.execute("INSERT INTO changes (job_id, at, state, progress, error, field) "
                       "SELECT job_id, ?, state, progress, error, field FROM jobs WHERE job_id = ?",
                       (now, jid))
        if entry.get("metrics"):
            db.executemany("INSERT OR REPLACE INTO metrics (job_id, name, value) VALUES (?, ?, ?)",
                           [(jid, k, v) for k, v in metric_rows(entry["metrics"])])

    def _import(self, journal: Path) -> int:
        """Build ``jobs.db`` from an old journal aside, then rename it into place."""
        records = read_journal(journal)
        tmp = self.path.with_name(f".{self.path.name}.importing")
        for p in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
            p.unlink(missing_ok=True)
        db = _connect(tmp, "FULL")
        try:
            db.executescript(_SCHEMA)
            _migrate_identity(db)
            db.execute("BEGIN IMMEDIATE")
            for jid, rec in records.items():
                self._write(db, jid, rec, rec.get("finished_at") or rec.get("submitted_at") or time.time())
            db.execute("COMMIT")
            db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            db.close()  # the last connection: the WAL is folded into the file and removed
        os.replace(tmp, self.path)
        _fsync_dir(self.path.parent)
        log.info("imported %d jobs from %s into %s", len(records), journal, self.path)
        return len(records)

    # ----- durability ----------------------------------------------------------------------

    def wait(self, n: int | None = None) -> None:
        """Until commit ``n`` (default: every commit so far) is fsynced and its ``then`` done.

        Parameters
        ----------
        n : a commit number from :meth:`append`.
        """
        if threading.current_thread() is self._thread:
            raise RuntimeError("Store.wait from a `then` callback would wait for itself")
        with self._cv:
            target = self._written if n is None else n
            while self._synced < target:
                self._cv.wait()

    def sync(self) -> None:
        """Every commit so far is fsynced when this returns."""
        self.wait()

    @property
    def synced(self) -> int:
        """Number of commits known to be fsynced."""
        return self._synced

    def _commit_loop(self) -> None:
        since_checkpoint = 0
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
                    self._fsync(self._wal_fd)
                except OSError as exc:  # committed to the kernel; nothing better to do than say so
                    self.on_error(f"fsync of {self._wal_path} failed: {exc}")
            for f in due:
                try:
                    f()
                except Exception as exc:  # noqa: BLE001 - one callback must not stop the commits
                    self.on_error(f"callback after a commit failed: {exc!r}")
            with self._cv:
                since_checkpoint += target - self._synced
                self._synced = target
                self._cv.notify_all()
            if since_checkpoint >= _CHECKPOINT_EVERY:
                since_checkpoint = 0
                self._checkpoint("PASSIVE")

    def _checkpoint(self, how: str) -> None:
        try:
            self._ckpt.execute(f"PRAGMA wal_checkpoint({how})")
        except sqlite3.Error as exc:
            self.on_error(f"checkpoint of {self.path} failed: {exc}")

    def close(self) -> None:
        """Sync every commit, stop the commit thread, fold the WAL into the file, close."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        self._thread.join()
        os.close(self._wal_fd)
        self._ckpt.close()
        self._db.close()  # the last connection of this process checkpoints the WAL

    # ----- reading -------------------------------------------------------------------------

    def load(self) -> dict[str, dict[str, Any]]:
        """The record of every job, in submission order, as the daemon keeps it in memory."""
        with self._cv:
            cur = self._db.execute(f"SELECT job_id, {', '.join(_COLUMNS)}, extra FROM jobs ORDER BY seq")
            rows = cur.fetchall()
        out: dict[str, dict[str, Any]] = {}
        for row in rows:
            rec: dict[str, Any] = {"job_id": row[0]}
            for k, v in zip(_COLUMNS, row[1:-1], strict=True):
                if v is not None:
                    rec[k] = json.loads(v) if k in _JSON_COLUMNS else v
            if row[-1]:
                rec.update(json.loads(row[-1]))
            out[row[0]] = rec
        return out

    def query(self, sql: str, params: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        """Rows of a read-only query on the store's connection (for tests and tools).

        Parameters
        ----------
        sql : the SELECT.
        params : its ``?`` parameters.
        """
        with self._cv:
            return self._db.execute(sql, params).fetchall()
