"""The scan-job daemon: jobs arrive as Zenoh queries, run one at a time, results land on disk.

Key expressions (the public contract; ``<s>`` is the scanner name):

- ``scanctl/<s>/jobs/submit`` (queryable): payload a job as JSON; reply ``{"job_id", "state"}``,
  or an error reply ``{"error", "field"}``.
- ``scanctl/<s>/jobs/<job_id>`` (queryable): ``{"job_id", "state", "progress", "error"?,
  "field"?, "metrics"?, "result"?}``; states queued, planning, running, done, failed, cancelled.
- ``scanctl/<s>/jobs/<job_id>/cancel`` (queryable): cancel a queued, planning or running job;
  the reply is the job's record once the job has stopped (state ``cancelled``, or ``done`` /
  ``failed`` when it ended first); an error reply for a job that had already finished.
- ``scanctl/<s>/jobs`` (queryable): ``{"jobs": [...]}``, every job and its state.
- ``scanctl/<s>/as/<user>/jobs/submit`` and ``.../as/<user>/jobs/<job_id>/cancel`` (queryable, a
  secured lab's daemon only): the same, recorded as done by ``<user>``, whom the lab's router
  authenticated (:mod:`scanctl.service.attribution`).
- ``scanctl/<s>/events``: a publication per state change and progress step, and (a job of
  ``scan.frames`` > 1) per frame: ``{"job_id", "state": "running", "frame": {frame, rms_x_m, ...}}``.
- ``scanctl/<s>/state``: decimated live telemetry of the running job.
- ``scanctl/<s>/alive``: liveliness token while the daemon serves.
- ``scanctl/<s>/info`` (queryable): ``{"scanner", "state"`` (idle, planning, running),
  ``"queued", "running", "planning", "jobs", "state_hz", "pid", "since"}``, for discovery
  (``scanctl scanners``, :func:`scanctl.service.client.scanners`).

Deployment: the daemon listens itself (``daemon.listen``, a Zenoh peer) or, with
``--connect`` / ``daemon.connect``, serves through a Zenoh router (``scanctl router``) as a Zenoh
client that listens nowhere; the key expressions are the same either way.

Threads: Zenoh callbacks only validate and queue (they never plan or block: the answer to the
cancel of a planning or running job is sent later, by the thread that records the job
stopped); a planner thread hands the oldest queued job to a planner *process*
(:mod:`scanctl.service.worker`, so planning never holds this process's GIL, which the loop and
the callbacks need) and waits for its table; cancelling a job while it plans kills that process
(a fresh one is started right after); a runner thread runs tables one at a time. While a
real-time job runs, no planning starts, so it never competes with the loop for the CPU either.
Every accepted job, state change and progress step is committed to the job store
(:mod:`scanctl.service.store`, ``<results_dir>/jobs.db``; the attribute keeps its old name,
``journal``) before it is announced: a submission is in the kernel before its ack, and its fsync
(power loss) follows at once on the store's commit thread, off the client's round trip; events go
out from that thread once their commit is fsynced, in commit order. A restarted daemon reports the
jobs it had; after a clean stop (SIGTERM, SIGINT: :meth:`Daemon.close` leaves
:data:`CLEAN_STOP` in the results folder) the jobs that were waiting or being planned are queued
again and run, while after a crash those it lost mid-way are ``failed`` ("daemon restarted",
field ``daemon``, ``lost`` saying what they were doing) at the progress they had reached.

What a daemon holds alone (:mod:`scanctl.service.claim`): its results folder (a ``flock``) and
its scanner name (no other live ``scanctl/<s>/alive`` when it starts). What a job may cost
(:mod:`scanctl.runtime.admission`): checked at submit against the scanner's ``limits``.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import logging.handlers
import os
import queue
import shutil
import signal
import socket
import sqlite3
import stat
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from drivers.base import DriverError
from plant_sim.files import atomic_write
from plant_sim.schema import ConfigError, ServiceError, check_schema
from scanctl.config.daemon import DaemonSettings, data_dir
from scanctl.config.job import job_schema, parse_job
from scanctl.config.scanner import ScannerConfig
from scanctl.learning.store import TableStore
from scanctl.planning.planner import precheck
from scanctl.planning.table import load_table
from scanctl.runtime.admission import check_cost, estimate
from scanctl.runtime.run import LEARNED_TABLE, Run, RunCancelled, RunHooks, RunSetup, setup
from scanctl.service.attribution import declare_attributed
from scanctl.service.claim import check_name_free, lock_results
from scanctl.service.session import listen_endpoints, open_session
from scanctl.service.store import TERMINAL, Store
from scanctl.service.worker import PlannerGone, PlannerProcess

log = logging.getLogger(__name__)

__all__ = ["CANCEL_MARGIN_S", "CLEAN_STOP", "Daemon", "StoreError", "serve", "error_body", "nonblocking_log"]

MAX_PAYLOAD = 1 << 20  # a job is a few hundred bytes; anything near this is garbage
CLEAN_STOP = "clean-stop.json"  # in the results folder: the daemon stopped cleanly (close() wrote it)
CANCEL_MARGIN_S = 3.0  # a running job's cancel is answered within loop.ramp_s + this, or an error says why


_job_schema = functools.cache(job_schema)  # built once, on the first job


def error_body(exc: Exception, field: str | None = None) -> dict[str, Any]:
    """The ``{"error", "field"}`` of an exception: a :class:`ConfigError`'s own field, else ``field``.

    Parameters
    ----------
    exc : what went wrong.
    field : the field to name when ``exc`` does not name one (e.g. ``"backend"``).
    """
    if isinstance(exc, ConfigError):
        return {"error": exc.reason, "field": exc.field}
    if isinstance(exc, StoreError):  # the daemon's fault, not the job's: clients exit 3, not 2
        return {"error": str(exc), "field": "daemon.store", "service": True}
    return {"error": str(exc) or type(exc).__name__, "field": field}


class StoreError(ServiceError):
    """The job store cannot take a change (a full disk): a service error, not bad input."""


def _fault_field(error: str | None) -> str:
    """The field a loop fault is charged to: the overrun policy's own faults, results that could
    not be written the results folder, else the backend."""
    if (error or "").startswith("results:"):
        return "daemon.results_dir"
    return "loop.overrun_policy" if (error or "").startswith("overrun policy") else "backend"


def _check_learning_model(job) -> None:
    """A job learning on a model file: the file is there (as the daemon sees it), at submit."""
    src = job.learning.model
    if job.learning.mode != "none" and src != "design" and not Path(src).is_file():
        raise ConfigError("learning.model", f"no model file {src} (as the daemon sees it: an absolute "
                          f"path, or relative to {Path.cwd()})")


Reply = Callable[[bool, dict[str, Any]], None]


class _QueryReply:
    """Answer one query once, maybe later than its callback (then the query is dropped, which
    sends Zenoh's final message); the reply's key is the query's, or ``key``."""

    def __init__(self, query, key: str | None = None):
        self.query = query
        self.key = key
        self._lock = threading.Lock()
        self.done = False

    def __call__(self, ok: bool, body: dict[str, Any]) -> None:
        with self._lock:
            if self.done:
                return
            self.done = True
        q, self.query = self.query, None
        try:
            if ok:
                q.reply(self.key or q.key_expr, json.dumps(body).encode())
            else:
                q.reply_err(json.dumps(body))
        except Exception:  # noqa: BLE001 - the querier is gone, or the session closed
            pass
        finally:
            try:
                q.drop()
            except Exception:  # noqa: BLE001
                pass


class _LazyTelemetry:
    """A :class:`RerunTelemetry` made only when the loop starts: a job cancelled before its first
    tick leaves no recording behind."""

    def __init__(self, path: Path, design):
        self.path, self.design, self.t = path, design, None

    def start(self, loop, table=None, **kw) -> None:
        from scanctl.runtime.telemetry import RerunTelemetry

        if self.t is None:  # one recording for all the frames of a job
            self.t = RerunTelemetry(self.path, design=self.design)
        self.t.start(loop, table, **kw)

    def stop(self) -> None:
        if self.t is not None:
            self.t.stop()

    def __getattr__(self, name: str):
        t = self.__dict__.get("t")
        if t is None:
            raise AttributeError(name)
        return getattr(t, name)


class _JobHooks:
    """The hooks of the daemon's running job: its cancel, the loop a cancel goes to, progress in the
    store, an event per frame, the live state stream."""

    def __init__(self, d: Daemon, jid: str, frames: int):
        self.d, self.jid, self.frames = d, jid, frames
        self.stop_state = threading.Event()  # set when the job has ended: the state stream stops
        self.last = 0.0

    def hooks(self, telemetry) -> RunHooks:
        return RunHooks(progress=self.progress, on_loop=self.on_loop, on_frame=self.on_frame,
                        telemetry=telemetry, cancel=self.cancel)

    def cancel(self) -> bool:
        # asked from the loop's thread at each progress step: a read of the flag, not the lock
        # (a store commit holding it must not stall a tick); on_loop decides under the lock
        return bool(self.d.jobs[self.jid].get("cancel")) or self.d.stopping.is_set()

    def on_loop(self, loop) -> None:
        d = self.d
        with d.lock:  # a stop before the loop exists: it never starts (stop() saw no loop)
            cancel = bool(d.jobs[self.jid].get("cancel")) or d.stopping.is_set()
            if not cancel:
                d.loop = loop  # from here a cancel goes to the loop
                # the loop starts right after this (the first frame's: later frames keep it)
                d.jobs[self.jid].setdefault("first_tick_at", time.time())
        if cancel:  # armed, never written: the run closes the driver, the outputs are still at 0 V
            raise RunCancelled
        if d.settings.state_hz > 0:
            threading.Thread(target=d._stream_state, args=(self.jid, loop, self.stop_state),
                             name="state", daemon=True).start()

    def progress(self, n: int, N: int) -> None:
        now = time.perf_counter()
        if now - self.last >= 0.2:
            self.last = now
            self.d._set(self.jid, progress=round(n / N, 4))

    def on_frame(self, row: dict[str, Any]) -> None:  # an event per frame of a job of frames
        if self.frames > 1:
            self.d._publish_event({"job_id": self.jid, "state": "running", "frame": row})


class Daemon:
    """One scanner's job service. ``start()``, then ``wait()``; ``stop()`` from any thread.

    Parameters
    ----------
    scanner : the loaded scanner config.
    settings : its ``daemon`` section (``listen`` there is the fallback endpoint).
    driver_factory : ``(setup, Ts) -> Driver``, a fresh driver per job.
    zenoh_config : a Zenoh json5 file (auth, ACL, TLS; maybe listen endpoints).
    clock : ``lockstep`` or ``realtime`` to override the scanner's ``loop.clock``.
    listen : endpoints given explicitly (``scanctl daemon --listen``); they win over the
        file's ``listen/endpoints``, which win over ``settings.listen``
        (:func:`scanctl.service.session.listen_endpoints`; a conflict is logged).
    connect : router endpoints given explicitly (``scanctl daemon --connect``), else
        ``settings.connect``; with any, the daemon serves through the router and listens
        nowhere (an explicit ``listen`` as well is a :class:`ConfigError`).
    """

    def __init__(self, scanner: ScannerConfig, settings: DaemonSettings, driver_factory,
                 zenoh_config: str | None = None, clock: str | None = None,
                 listen: Sequence[str] | None = None, connect: Sequence[str] | None = None):
        self.scanner = scanner
        self.settings = settings
        self.driver_factory = driver_factory
        self.zenoh_config = zenoh_config
        self.connect = list(connect or settings.connect)
        if self.connect and listen:
            raise ConfigError("listen", "a daemon serving through a router (--connect) listens nowhere; "
                              "give --listen or --connect, not both")
        self.listen = [] if self.connect else listen_endpoints(listen, zenoh_config, settings.listen)
        self.prefix = f"scanctl/{scanner.name}"
        self.jobs: dict[str, dict[str, Any]] = {}
        self.queue: collections.deque[str] = collections.deque()
        self.lock = threading.Condition()
        self.ready: collections.deque[tuple[str, RunSetup, Any, float]] = collections.deque()
        self.planning_id: str | None = None  # the job the planner process is on
        self.running_id: str | None = None
        self.loop = None
        self.on_stopped: dict[str, list[Reply]] = {}  # cancels answered once their job has stopped
        self.cancel_reply_s = scanner.loop.ramp_s + CANCEL_MARGIN_S
        self.stopping = threading.Event()
        self.results = settings.results_dir or data_dir() / scanner.name
        self.results.mkdir(parents=True, exist_ok=True)
        # one daemon per results folder: held before the store is touched (a second daemon
        # would fail the first one's running jobs as lost)
        self.folder_lock = lock_results(self.results, {"scanner": scanner.name, "listen": self.listen,
                                                       "connect": self.connect})
        try:
            self.journal = Store(self.results / "jobs.db", scanner=scanner.name,
                                 legacy_journal=self.results / "journal.jsonl", on_error=log.error)
        except BaseException:
            self.folder_lock.release()
            raise
        self._recover()
        # everything a job needs that does not depend on the job, validated once at start
        self.clock = clock or scanner.loop.clock
        self.design = scanner.design_model()
        self.worker = PlannerProcess(scanner)
        self.threads: list[threading.Thread] = []

    # ----- store and records ---------------------------------------------------------------

    def _recover(self) -> None:
        """Load the store: finished jobs as they were; after a clean stop (:meth:`close` left
        :data:`CLEAN_STOP`), the jobs it left queued queued again, in submission order; after a
        crash, the unfinished ones failed (daemon restarted) at the progress they had reached,
        ``lost`` saying what they were doing."""
        jobs = self.journal.load()
        marker = self.results / CLEAN_STOP
        clean = _read_marker(marker)
        unfinished = [j for j, r in jobs.items() if r.get("state") not in TERMINAL]
        for partial in self.results.glob(".*.partial"):
            shutil.rmtree(partial, ignore_errors=True)
        self.jobs = jobs
        for jid in unfinished:
            was = jobs[jid].get("state")
            if clean is not None and was == "queued":
                change = {"note": f"queued again: the daemon stopped cleanly at {_utc(clean)} with this job "
                                  "waiting, and has started again"}
                self.queue.append(jid)
            else:
                change = {"state": "failed", "error": "daemon restarted", "field": "daemon",
                          "finished_at": time.time(),
                          "lost": f"the daemon ended without a clean stop (killed, crashed or lost power) "
                                  f"while this job was {was}"}
            jobs[jid].update(change)
            self._store({"job_id": jid, **change})
        self.journal.sync()
        marker.unlink(missing_ok=True)  # from here, an end without close() is a crash again

    def _store(self, entry: dict[str, Any], then: Callable[[], Any] | None = None) -> int | None:
        """Commit one change; a store that cannot take it (a full disk) is logged, and the
        daemon goes on with the change in memory (``None``: not committed)."""
        try:
            return self.journal.append(entry, sync=False, then=then)
        except sqlite3.Error as exc:
            log.error("job store %s: cannot record %s: %s", self.journal.path, entry, exc)
            if then is not None:
                then()
            return None

    def _set(self, jid: str, **change: Any) -> None:
        """Change a job's record: store first, then memory, then the event.

        The event is published by the store's commit thread once the commit is fsynced, so every
        event goes out in commit order (a job's queued, planning, running, done); this returns
        after that, without holding the lock across the fsync. A progress step (called on the
        loop's thread) is stored alike but not waited for. A change to a terminal state
        answers the cancels waiting for it.
        """
        progress_only = set(change) == {"progress"}
        with self.lock:
            rec = self.jobs[jid]
            event = {k: change[k] if k in change else rec.get(k)
                     for k in ("job_id", "state", "progress", "error", "field", "outcome")}
            n = self._store({"job_id": jid, **change}, then=lambda: self._publish_event(event))
            rec.update(change)
            waiting = self.on_stopped.pop(jid, []) if change.get("state") in TERMINAL else []
            self.lock.notify_all()
        if progress_only:
            return
        if n is not None:
            self.journal.wait(n)
        for reply in waiting:
            reply(True, self.public(jid))

    def _publish_event(self, event: dict[str, Any]) -> None:
        try:
            self.events.put(json.dumps(event))
        except Exception:  # noqa: BLE001 - a closed session at shutdown
            pass

    def public(self, jid: str) -> dict[str, Any]:
        """The record of job ``jid`` as clients see it.

        Parameters
        ----------
        jid : the job's id.
        """
        rec = self.jobs[jid]
        out = {k: rec.get(k) for k in ("job_id", "state", "progress")}
        for k in ("error", "field", "outcome", "exit_code", "metrics", "result", "submitted_at", "started_at",
                  "first_tick_at", "finished_at", "submitted_by", "cancelled_by", "note", "lost"):
            if rec.get(k) is not None:
                out[k] = rec[k]
        return out

    # ----- zenoh ---------------------------------------------------------------------------

    def start(self) -> None:
        """Open the session (a taken endpoint fails at once), start the planner process and wait
        until it is ready, then serve."""
        if self.connect:
            self.session = open_session(connect=self.connect, config_file=self.zenoh_config, mode="client")
        else:
            self.session = open_session(listen=list(self.listen), config_file=self.zenoh_config)
        self.since = time.time()
        try:
            check_name_free(self.session, self.scanner.name)  # one daemon per scanner name
            self.worker.start()  # spawned: it must not inherit a zenoh session or threads
            self.events = self.session.declare_publisher(f"{self.prefix}/events")
            self.state_pub = self.session.declare_publisher(f"{self.prefix}/state")
            self.queryable = self.session.declare_queryable(f"{self.prefix}/jobs/**", self._on_query)
            self.info_queryable = self.session.declare_queryable(f"{self.prefix}/info", self._on_info)
            self.attributed = declare_attributed(self)  # a lab daemon's scanctl/<s>/as/<user>/jobs/...
            self.token = self.session.liveliness().declare_token(f"{self.prefix}/alive")
        except BaseException:
            self.worker.close()
            self.session.close()
            raise
        self.threads = [threading.Thread(target=self._planner, name="planner", daemon=True),
                        threading.Thread(target=self._runner, name="runner", daemon=True)]
        for t in self.threads:
            t.start()
        log.info("daemon for scanner %s %s %s; results in %s", self.scanner.name,
                 "connected to" if self.connect else "listening on", ", ".join(self.connect or self.listen),
                 self.results)

    def info(self) -> dict[str, Any]:
        """What ``scanctl scanners`` shows of this daemon: its state, queue and running job."""
        with self.lock:
            running, planning = self.running_id, self.planning_id
            return {"scanner": self.scanner.name,
                    "state": "running" if running else "planning" if planning else "idle",
                    "queued": len(self.queue) + len(self.ready), "running": running, "planning": planning,
                    "jobs": len(self.jobs), "state_hz": self.settings.state_hz, "pid": os.getpid(),
                    "since": self.since, "host": socket.gethostname(), "listen": list(self.listen),
                    "connect": list(self.connect), "results": str(self.results)}

    def _on_info(self, query) -> None:
        reply = _QueryReply(query, f"{self.prefix}/info")  # its own key: a scanctl/*/info get hears all
        try:
            reply(True, self.info())
        except Exception as exc:  # noqa: BLE001
            reply(False, error_body(exc))

    def _on_query(self, query) -> None:
        reply = _QueryReply(query)
        try:
            ke = query.key_expr
            key = str(ke)
            rest = key[len(self.prefix) + len("/jobs"):].strip("/")
            parts = rest.split("/") if rest else []
            if not parts:
                reply(True, {"jobs": [self.public(j) for j in list(self.jobs)]})
            elif parts == ["submit"]:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                reply(True, self.submit(raw))  # in the store (the kernel) when submit returns
                # nothing after the reply: the fsync, the queued event and waking the planner
                # follow on the store's commit thread
            elif len(parts) == 1:
                reply(True, self.status(parts[0]))
            elif len(parts) == 2 and parts[1] == "cancel":
                self.cancel(parts[0], reply)  # answered now, or once the job has stopped
            else:
                raise ConfigError("key", f"unknown key expression {key}")
        except Exception as exc:  # noqa: BLE001 - nothing a client sends may kill the daemon
            reply(False, error_body(exc))

    # ----- the three requests --------------------------------------------------------------

    def submit(self, raw: bytes) -> dict[str, Any]:
        """Validate and queue a job; ``{"job_id", "state": "queued"}``, or :class:`ConfigError`.

        The message is checked against the job's JSON Schema (``scanctl schema job``) before
        anything else, the error naming the field and the reason; then by :func:`parse_job`
        (the rules across fields), the planner's precheck and the job's cost.

        Parameters
        ----------
        raw : the job as JSON bytes.
        """
        if len(raw) > MAX_PAYLOAD:
            raise ConfigError("payload", f"{len(raw)} bytes is not a job (limit {MAX_PAYLOAD})")
        try:
            text = raw.decode("utf-8")
            data = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError("payload", f"not a JSON job: {exc}") from exc
        check_schema(data, _job_schema(), "job")  # the published schema first, as any client checks
        job = parse_job(data)  # then what joins several fields
        precheck(job, self.scanner, self.design)
        _check_learning_model(job)
        cost = estimate(job, rrd=self.settings.rrd)
        job_dict = job.to_dict()
        with self.lock:
            if len(self.queue) >= self.settings.queue_size:
                raise ConfigError("queue", f"queue full: {len(self.queue)} jobs waiting "
                                  f"(daemon.queue_size {self.settings.queue_size})")
            check_cost(job, cost, self.scanner.limits, self.results, pending_disk=self._pending_disk())
            jid = os.urandom(6).hex()  # 48 random bits, as uuid4().hex[:12]
            while jid in self.jobs:
                jid = os.urandom(6).hex()
            rec = {"job_id": jid, "state": "queued", "progress": 0.0, "job": job_dict,
                   "submitted_at": time.time(), "cost": cost.to_dict()}
            try:
                self.journal.append(rec, sync=False, then=lambda: self._accepted(jid))
            except sqlite3.Error as exc:  # a full disk: the job is not taken, and the daemon says why
                raise StoreError(f"the job store {self.journal.path} cannot take the job: {exc}") from exc
            self.jobs[jid] = rec
            self.queue.append(jid)
        return {"job_id": jid, "state": "queued"}

    def _pending_disk(self) -> float:
        """Disk promised to the jobs not finished yet (their estimates), bytes; under the lock. The
        running job's is held on the disk already (:func:`scanctl.runtime.admission.hold_disk`)."""
        return sum((self.jobs[j].get("cost") or {}).get("disk_bytes", 0.0) for j in self.jobs
                   if self.jobs[j].get("state") not in TERMINAL and j != self.running_id)

    def _accepted(self, jid: str) -> None:
        """On the store's commit thread, once the job's commit is fsynced: announce, wake the planner."""
        self._publish_event({"job_id": jid, "state": "queued", "progress": 0.0, "error": None, "field": None})
        with self.lock:
            self.lock.notify_all()

    def status(self, jid: str) -> dict[str, Any]:
        """The record of job ``jid``; :class:`ConfigError` (field ``job_id``) for an unknown one.

        Parameters
        ----------
        jid : the job's id.
        """
        if jid not in self.jobs:
            raise ConfigError("job_id", f"unknown job {jid!r}")
        return self.public(jid)

    def cancel(self, jid: str, reply: Reply) -> None:
        """Cancel job ``jid``; ``reply(ok, body)`` hears the outcome once.

        A queued job (or one planned and waiting for the runner) is dropped and answered at once;
        a planning one has its planner process killed, a running one ramps to zero, and either is
        answered with its record once the runner or planner has recorded it stopped (normally
        ``cancelled``; ``done`` or ``failed`` if it ended first). If that takes longer than
        ``loop.ramp_s`` + :data:`CANCEL_MARGIN_S`, the answer is an error saying it is still
        stopping. An unknown or finished job raises :class:`ConfigError` (field ``job_id``).

        Parameters
        ----------
        jid : the job's id.
        reply : called once with ``(True, record)`` or ``(False, {"error", "field"})``.
        """
        kill = False
        loop = None
        with self.lock:
            if jid not in self.jobs:
                raise ConfigError("job_id", f"unknown job {jid!r}")
            state = self.jobs[jid]["state"]
            if state in TERMINAL:
                raise ConfigError("job_id", f"job {jid} is already {state}: nothing to cancel")
            self.jobs[jid]["cancel"] = True
            dropped = False
            if jid in self.queue:
                self.queue.remove(jid)
                dropped = True
            else:
                for item in self.ready:  # planned, waiting for the runner
                    if item[0] == jid:
                        self.ready.remove(item)
                        dropped = True
                        break
            if not dropped:
                self.on_stopped.setdefault(jid, []).append(reply)
                kill = self.planning_id == jid
                loop = self.loop if self.running_id == jid else None
        if dropped:
            self._set(jid, state="cancelled", finished_at=time.time())
            reply(True, self.public(jid))
            return
        if kill:
            self.worker.kill()  # the planner thread records it cancelled at once
        if loop is not None:
            loop.cancel()  # the runner ramps to zero and records the job as cancelled
        # (neither: the runner is starting its driver; it sees the flag before the first tick)
        t = threading.Timer(self.cancel_reply_s, self._cancel_overdue, args=(jid, reply))
        t.daemon = True
        t.start()

    def _cancel_overdue(self, jid: str, reply: Reply) -> None:
        with self.lock:
            state = self.jobs[jid]["state"]
            if state in TERMINAL:
                return  # answered (or about to be) by _set
            waiting = self.on_stopped.get(jid, [])
            if reply in waiting:
                waiting.remove(reply)
        reply(False, {"error": f"job {jid} is still {state} {self.cancel_reply_s:g} s after the cancel; it "
                               "stops as soon as it can (ask its status)", "field": "job_id"})

    # ----- planner and runner --------------------------------------------------------------

    def _planner(self) -> None:
        while not self.stopping.is_set():
            with self.lock:
                while not self.stopping.is_set() and (
                        not self.queue or len(self.ready) >= 1
                        or (self.running_id is not None and self.clock == "realtime")):
                    self.lock.wait(0.5)
                if self.stopping.is_set():
                    return
                jid = self.queue.popleft()
                self.planning_id = jid  # from here a cancel kills the planner process
            self._set(jid, state="planning")
            table, err, plan_s = None, None, 0.0
            try:
                s = self._setup(jid)
                t0 = time.perf_counter()
                table = self.worker.plan(self.jobs[jid]["job"])
                plan_s = time.perf_counter() - t0
            except Exception as exc:  # noqa: BLE001 - a job that cannot be planned fails alone
                err = exc
            with self.lock:
                self.planning_id = None
                cancelled = bool(self.jobs[jid].get("cancel"))
                if err is None and not cancelled:
                    self.ready.append((jid, s, table, plan_s))
                    self.lock.notify_all()
            if self.stopping.is_set() and err is not None:
                return  # stop() killed the planner: the job stays planning (a restart fails it)
            if cancelled:
                self._set(jid, state="cancelled", finished_at=time.time())
            elif err is not None:
                self._set(jid, state="failed", finished_at=time.time(), **error_body(err, "planner"))
            # a killed process may not be reaped yet when its pipe closes: a plan that lost its
            # process always gets a fresh one, whatever is_alive says at this instant
            if (isinstance(err, PlannerGone) or not self.worker.alive) and not self.stopping.is_set():
                try:
                    self.worker.start()  # killed by a cancel (or crashed): a fresh one, warm
                except Exception as exc:  # noqa: BLE001 - the next job tries again and fails with it
                    if not self.stopping.is_set():
                        log.error("cannot restart the planner process: %s", exc)

    def _setup(self, jid: str) -> RunSetup:
        return setup(parse_job(self.jobs[jid]["job"]), self.scanner, clock=self.clock, design=self.design)

    def _runner(self) -> None:
        while not self.stopping.is_set():
            with self.lock:
                while not self.stopping.is_set() and not self.ready:
                    self.lock.wait(0.5)
                if self.stopping.is_set():
                    return
                jid, s, table, plan_s = self.ready.popleft()
                self.running_id = jid
            try:
                self._run_job(jid, s, table, plan_s)
            finally:
                with self.lock:
                    self.running_id = None
                    self.loop = None
                    self.lock.notify_all()

    def _cancel_requested(self, jid: str) -> bool:
        with self.lock:
            return bool(self.jobs[jid].get("cancel"))

    def _run_job(self, jid: str, s: RunSetup, table, plan_s: float) -> None:
        """Run a planned job (a :class:`~scanctl.runtime.run.Run`) into ``.<job>.partial``, then
        record what it gave; a job cancelled before its first tick leaves nothing behind."""
        partial = self.results / f".{jid}.partial"
        shutil.rmtree(partial, ignore_errors=True)
        self._set(jid, state="running", started_at=time.time())
        telemetry = _LazyTelemetry(partial / "run.rrd", s.design) if self.settings.rrd else None
        job = _JobHooks(self, jid, s.job.scan.frames)
        # a learning job starts from the table the last identical job learned (learning.reset: anew)
        tables = TableStore(self.results / "learned")
        learn = s.job.learning.mode != "none"
        fresh = not learn or s.job.learning.reset
        start = None if fresh else tables.load(self.scanner.name, table, s.job.hash())
        run = Run(s, self.driver_factory, partial, job.hooks(telemetry), start, "daemon.results_dir")
        try:
            m = run.run(table, plan_s)
        except RunCancelled:
            shutil.rmtree(partial, ignore_errors=True)
            if self.stopping.is_set() and not self._cancel_requested(jid):
                self._set(jid, state="queued")  # the daemon stopped before its first tick: it runs after
            else:
                self._set(jid, state="cancelled", finished_at=time.time())
            return
        except Exception as exc:  # noqa: BLE001 - the daemon outlives any one job
            shutil.rmtree(partial, ignore_errors=True)
            body = error_body(exc, "backend" if isinstance(exc, DriverError) else "runtime")
            self._set(jid, state="failed", finished_at=time.time(), **body)
            return
        finally:
            job.stop_state.set()
        self._record_run(jid, s, m, partial, tables if learn else None)

    def _record_run(self, jid: str, s: RunSetup, m: dict[str, Any], partial: Path,
                    tables: TableStore | None) -> None:
        """The job's results folder appears (``partial`` renamed), its learned table is stored
        (``tables``: a learning job's store) and its end recorded."""
        final = self.results / jid
        rescued = (m.get("results") or {}).get("rescued_to")
        try:
            partial.rename(final)  # the whole result directory appears at once
        except OSError as exc:  # a results disk gone read-only: what was written stays where it is
            log.error("results of job %s stay in %s: %s", jid, partial, exc)
            final = partial
        if rescued and not any(final.iterdir()):
            final = Path(rescued)  # nothing could be written here: the rescue folder has it all
        if tables is not None and m["state"] == "stopped" and (final / LEARNED_TABLE).exists():
            tables.save(self.scanner.name, load_table(final / LEARNED_TABLE), s.job.hash())
        m["result_path"] = str(final)
        field = None
        if m.get("supervisor"):  # stopped by the supervisor (unstable, sensor over-range): exit code 5
            state, err, field = "failed", m["error"], "supervisor"
        elif m["state"] == "faulted":
            state, err, field = "failed", m["error"], _fault_field(m["error"])
        elif m["reason"] in ("cancelled", "interrupted"):
            state, err = "cancelled", None
        else:
            state, err = "done", None
        first = {k: self.jobs[jid][k] for k in ("first_tick_at",) if k in self.jobs[jid]}  # kept in the store
        self._set(jid, state=state, error=err, field=field, outcome=m.get("outcome"),
                  exit_code=m.get("exit_code"), progress=round(m["ticks"] / max(m["ticks_planned"], 1), 4),
                  metrics=_metrics_summary(m), result=str(final), finished_at=time.time(), **first)

    def _stream_state(self, jid: str, loop, stop: threading.Event) -> None:
        """Latest sample of the running job, ``state_hz`` times a second."""
        period = 1.0 / self.settings.state_hz
        while not stop.wait(period):
            if self.loop is not loop:  # the next frame's loop (or none): its own thread streams it
                return
            rec = loop.rec
            n = rec.n - 1
            if n < 0:
                continue
            msg = {"job_id": jid, "tick": n, "t": float(rec.t[n]), "at": time.time(),
                   "w_ref": rec.w_ref[n].tolist(), "w": rec.w[n].tolist(),
                   "u_ff": rec.u_ff[n].tolist(), "u_fb": rec.u_fb[n].tolist(), "u": rec.u[n].tolist()}
            try:
                self.state_pub.put(json.dumps(msg))
            except Exception:  # noqa: BLE001
                return

    # ----- lifecycle -----------------------------------------------------------------------

    def stop(self) -> None:
        """Stop serving: a plan in progress is killed, a running job ramps to zero."""
        self.stopping.set()
        with self.lock:
            loop = self.loop
            self.lock.notify_all()
        self.worker.kill()
        if loop is not None:
            loop.cancel()

    def wait(self) -> None:
        """Until the planner and runner threads have ended."""
        for t in self.threads:
            while t.is_alive():
                t.join(0.2)

    def close(self) -> None:
        """Stop, wait, answer the cancels still waiting, close the session, planner and store."""
        self.stop()
        self.wait()
        with self.lock:
            waiting = [(jid, r) for jid, rs in self.on_stopped.items() for r in rs]
            self.on_stopped.clear()
        for jid, reply in waiting:
            reply(False, {"error": f"the daemon stopped before job {jid} did", "field": "daemon"})
        self._leave_queued()
        try:
            self.token.undeclare()
        except Exception:  # noqa: BLE001
            pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        self.worker.close()
        self.journal.close()
        try:
            stamp = json.dumps({"at": time.time()}).encode()
            atomic_write(self.results / CLEAN_STOP, lambda fh: fh.write(stamp))
        except OSError as exc:
            log.error("cannot mark the clean stop in %s (the next start fails the queued jobs): %s",
                      self.results, exc)
        self.folder_lock.release()

    def _leave_queued(self) -> None:
        """On a clean stop: the jobs planned or being planned go back to ``queued`` (the next
        start runs them with those queued); the running one has recorded itself stopped."""
        with self.lock:
            back = [j for j, r in self.jobs.items() if r.get("state") in ("planning", "queued")]
            self.queue.clear()
            self.ready.clear()
        for jid in back:
            if self.jobs[jid]["state"] != "queued":
                self._set(jid, state="queued")


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t))


def _read_marker(path: Path) -> float | None:
    """The time of the clean stop a marker file records, or ``None`` (no marker: a crash)."""
    try:
        at = json.loads(path.read_text()).get("at")
        return float(at) if isinstance(at, int | float) else None
    except (OSError, ValueError, AttributeError):
        return None


def _metrics_summary(m: dict[str, Any]) -> dict[str, Any]:
    keys = ("mode", "ticks", "ticks_planned", "ticks_per_s", "rms_error_m", "max_error_m", "overruns",
            "lateness_us", "u_ff_rms_v", "u_fb_rms_v", "clamps", "reason", "error", "saturated",
            "saturation", "ramp_ticks", "planner", "frames", "learning", "outcome", "exit_code",
            "worst_frame", "saturated_frames", "supervisor", "results")
    return {k: m.get(k) for k in keys}


def serve(d: Daemon) -> int:
    """Run until SIGTERM or SIGINT; the running job (if any) ramps to zero.

    The signal handler does no I/O (a log line written to a full or broken stderr pipe could
    block it, and with it the stop): it only sets the stop, and the log goes through
    :func:`nonblocking_log`.

    Parameters
    ----------
    d : the daemon, not yet started.
    """
    def handler(signum, frame):
        d.stopping.set()
        threading.Thread(target=d.stop, name="stop", daemon=True).start()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    try:
        d.start()
    except BaseException:
        d.journal.close()
        d.folder_lock.release()
        raise
    try:
        print(json.dumps({"ready": True, "scanner": d.scanner.name, "listen": list(d.listen),
                          "connect": list(d.connect), "results": str(d.results)}), flush=True)
    except OSError:  # nobody reads stdout (any more): serve all the same
        pass
    try:
        while not d.stopping.is_set():
            d.stopping.wait(0.5)
        log.info("stopping")
    finally:
        d.close()
    return 0


class _DropWhenFull(logging.handlers.QueueHandler):
    """A queue handler that drops a record rather than wait for room."""

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            pass


def nonblocking_log(loggers: Sequence[str] = ("plant_sim", "drivers", "scanctl"), size: int = 10000) -> None:
    """Let no thread of the daemon wait on its log stream: records go to a bounded queue that one
    thread writes out (a record that finds it full is dropped), and a stderr that is a pipe is
    made non-blocking (a line a full pipe cannot take is dropped), so a stderr whose reader has
    gone (a broken pipe) or stopped reading (a full pipe) blocks no thread: not a job, a reply, the
    shutdown, nor logging's flush at exit.

    Parameters
    ----------
    loggers : the loggers whose handlers move behind the queue.
    size : records the queue holds.
    """
    q: queue.Queue = queue.Queue(size)
    handlers: list[logging.Handler] = []
    for name in loggers:
        lg = logging.getLogger(name)
        handlers += [h for h in lg.handlers if h not in handlers]
        lg.handlers[:] = [_DropWhenFull(q)]
    logging.handlers.QueueListener(q, *handlers).start()  # a daemon thread: exit never waits for it
    try:  # and that thread drops what a full pipe cannot take (logging's exit flush waits for it)
        mode = os.fstat(2).st_mode
        if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
            os.set_blocking(2, False)
    except OSError:  # no stderr at all
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: scanctl daemon")
