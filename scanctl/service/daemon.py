"""The scan-job daemon: jobs arrive as Zenoh queries, run one at a time, results land on disk.

Key expressions (the public contract; ``<s>`` is the scanner name):

- ``scanctl/<s>/jobs/submit`` (queryable): payload a job as JSON; reply ``{"job_id", "state"}``,
  or an error reply ``{"error", "field"}``.
- ``scanctl/<s>/jobs/<job_id>`` (queryable): ``{"job_id", "state", "progress", "error"?,
  "metrics"?, "result"?}``; states queued, planning, running, done, failed, cancelled.
- ``scanctl/<s>/jobs/<job_id>/cancel`` (queryable): cancel a queued or running job.
- ``scanctl/<s>/jobs`` (queryable): ``{"jobs": [...]}``, every job and its state.
- ``scanctl/<s>/events``: a publication per state change and progress step.
- ``scanctl/<s>/state``: decimated live telemetry of the running job.
- ``scanctl/<s>/alive``: liveliness token while the daemon serves.

Threads: Zenoh callbacks only validate and queue (they never plan or block); a planner thread
hands the oldest queued job to a planner *process* (so planning never holds this process's
GIL, which the loop and the callbacks need) and waits for its table; a runner thread runs
tables one at a time. While a real-time job runs, no planning starts, so it never competes with
the loop for the CPU either.
Every accepted job and state change goes to the journal before it is announced: a submission is
in the kernel before its ack, and its fsync (power loss) follows at once on the journal's commit
thread, off the client's round trip; events go out from that thread once their line is fsynced, in
journal order. A restarted daemon reports the jobs it had, and those it lost mid-way as ``failed``
("daemon restarted").
"""

from __future__ import annotations

import collections
import json
import logging
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from plant_sim.cache import model_from
from plant_sim.schema import ConfigError
from scanctl.config.job import parse_job
from scanctl.config.scanner import ScannerConfig
from scanctl.planning.planner import plan, precheck
from scanctl.runtime.run import RunSetup, execute, setup
from scanctl.service.journal import TERMINAL, Journal
from scanctl.service.session import open_session
from scanctl.service.settings import DaemonSettings

log = logging.getLogger(__name__)

__all__ = ["Daemon", "serve", "error_body"]

MAX_PAYLOAD = 1 << 20  # a job is a few hundred bytes; anything near this is garbage


def error_body(exc: Exception) -> dict[str, Any]:
    if isinstance(exc, ConfigError):
        return {"error": exc.reason, "field": exc.field}
    return {"error": str(exc) or type(exc).__name__, "field": None}


class Daemon:
    """One scanner's job service. ``start()``, then ``wait()``; ``stop()`` from any thread."""

    def __init__(self, scanner: ScannerConfig, settings: DaemonSettings, driver_factory,
                 zenoh_config: str | None = None, clock: str | None = None):
        self.scanner = scanner
        self.settings = settings
        self.driver_factory = driver_factory
        self.zenoh_config = zenoh_config
        self.prefix = f"scanctl/{scanner.name}"
        self.jobs: dict[str, dict[str, Any]] = {}
        self.queue: collections.deque[str] = collections.deque()
        self.lock = threading.Condition()
        self.ready: collections.deque[tuple[str, RunSetup, Any, float]] = collections.deque()
        self.running_id: str | None = None
        self.loop = None
        self.stopping = threading.Event()
        self.results = settings.results_dir
        self.results.mkdir(parents=True, exist_ok=True)
        self._recover()
        self.journal = Journal(self.results / "journal.jsonl", on_error=log.error)
        # everything a job needs that does not depend on the job, validated once at start
        self.clock = clock or scanner.loop.clock
        self.design = model_from(scanner.design_model_path)

    # ----- journal and records -------------------------------------------------------------

    def _recover(self) -> None:
        """Replay the journal: finished jobs as they were, lost ones failed (daemon restarted)."""
        path = self.results / "journal.jsonl"
        jobs = Journal.replay(path)
        lost = [j for j, r in jobs.items() if r.get("state") not in TERMINAL]
        for partial in self.results.glob(".*.partial"):
            shutil.rmtree(partial, ignore_errors=True)
        self.jobs = jobs
        if lost:
            j = Journal(path)
            for jid in lost:
                rec = jobs[jid]
                rec.update(state="failed", error="daemon restarted", finished_at=time.time())
                j.append({"job_id": jid, "state": "failed", "error": "daemon restarted",
                          "finished_at": rec["finished_at"]})
            j.close()

    def _set(self, jid: str, **change: Any) -> None:
        """Change a job's record: journal first, then memory, then the event.

        The event is published by the journal's commit thread once the line is fsynced, so every
        event goes out in journal order (a job's queued, planning, running, done); this returns
        after that, without holding the lock across the fsync. A progress step is not journaled
        and is published at once.
        """
        journaled = set(change) != {"progress"}
        with self.lock:
            rec = self.jobs[jid]
            event = {k: change[k] if k in change else rec.get(k)
                     for k in ("job_id", "state", "progress", "error")}
            if journaled:
                n = self.journal.append({"job_id": jid, **change}, sync=False,
                                        then=lambda: self._publish_event(event))
            rec.update(change)
            self.lock.notify_all()
        if journaled:
            self.journal.wait(n)
        else:
            self._publish_event(event)

    def _publish_event(self, event: dict[str, Any]) -> None:
        try:
            self.events.put(json.dumps(event))
        except Exception:  # noqa: BLE001 - a closed session at shutdown
            pass

    def public(self, jid: str) -> dict[str, Any]:
        rec = self.jobs[jid]
        out = {k: rec.get(k) for k in ("job_id", "state", "progress")}
        for k in ("error", "field", "metrics", "result", "submitted_at", "started_at", "first_tick_at",
                  "finished_at"):
            if rec.get(k) is not None:
                out[k] = rec[k]
        return out

    # ----- zenoh ---------------------------------------------------------------------------

    def start(self) -> None:
        # spawn, not fork: the planner process must not inherit a zenoh session or threads
        self.pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_planner_init, initargs=(self.scanner, os.getpid()))
        self.pool.submit(_plan_in_worker, None).result()  # loaded and ready before we serve
        self.session = open_session(listen=list(self.settings.listen), config_file=self.zenoh_config)
        self.events = self.session.declare_publisher(f"{self.prefix}/events")
        self.state_pub = self.session.declare_publisher(f"{self.prefix}/state")
        self.queryable = self.session.declare_queryable(f"{self.prefix}/jobs/**", self._on_query)
        self.token = self.session.liveliness().declare_token(f"{self.prefix}/alive")
        self.threads = [threading.Thread(target=self._planner, name="planner", daemon=True),
                        threading.Thread(target=self._runner, name="runner", daemon=True)]
        for t in self.threads:
            t.start()
        log.info("daemon for scanner %s listening on %s; results in %s", self.scanner.name,
                 ", ".join(self.settings.listen), self.results)

    def _on_query(self, query) -> None:
        try:
            ke = query.key_expr
            key = str(ke)
            rest = key[len(self.prefix) + len("/jobs"):].strip("/")
            parts = rest.split("/") if rest else []
            if not parts:
                body = {"jobs": [self.public(j) for j in list(self.jobs)]}
            elif parts == ["submit"]:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                body = self.submit(raw)  # in the journal (the kernel) when this returns
                # nothing after the reply: zenoh sends it when this callback returns; the fsync,
                # the queued event and waking the planner follow on the journal's commit thread
            elif len(parts) == 1:
                body = self.status(parts[0])
            elif len(parts) == 2 and parts[1] == "cancel":
                body = self.cancel(parts[0])
            else:
                raise ConfigError("key", f"unknown key expression {key}")
            query.reply(ke, json.dumps(body).encode())  # the query's own key, parsed once
        except Exception as exc:  # noqa: BLE001 - nothing a client sends may kill the daemon
            try:
                query.reply_err(json.dumps(error_body(exc)))
            except Exception:  # noqa: BLE001 - the querier is gone
                pass

    # ----- the three requests --------------------------------------------------------------

    def submit(self, raw: bytes) -> dict[str, Any]:
        if len(raw) > MAX_PAYLOAD:
            raise ConfigError("payload", f"{len(raw)} bytes is not a job (limit {MAX_PAYLOAD})")
        try:
            text = raw.decode("utf-8")
            data = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError("payload", f"not a JSON job: {exc}") from exc
        job = parse_job(data)
        precheck(job, self.scanner, self.design)
        job_dict = job.to_dict()
        with self.lock:
            if len(self.queue) >= self.settings.queue_size:
                raise ConfigError("queue", f"queue full: {len(self.queue)} jobs waiting "
                                  f"(daemon.queue_size {self.settings.queue_size})")
            jid = os.urandom(6).hex()  # 48 random bits, as uuid4().hex[:12]
            while jid in self.jobs:
                jid = os.urandom(6).hex()
            rec = {"job_id": jid, "state": "queued", "progress": 0.0, "job": job_dict,
                   "submitted_at": time.time()}
            self.journal.append(rec, sync=False, then=lambda: self._accepted(jid))
            self.jobs[jid] = rec
            self.queue.append(jid)
        return {"job_id": jid, "state": "queued"}

    def _accepted(self, jid: str) -> None:
        """On the journal's commit thread, once the job's line is fsynced: announce, wake the planner."""
        self._publish_event({"job_id": jid, "state": "queued", "progress": 0.0, "error": None})
        with self.lock:
            self.lock.notify_all()

    def status(self, jid: str) -> dict[str, Any]:
        if jid not in self.jobs:
            raise ConfigError("job_id", f"unknown job {jid!r}")
        return self.public(jid)

    def cancel(self, jid: str) -> dict[str, Any]:
        with self.lock:
            if jid not in self.jobs:
                raise ConfigError("job_id", f"unknown job {jid!r}")
            state = self.jobs[jid]["state"]
            if state in TERMINAL:
                return self.public(jid)
            self.jobs[jid]["cancel"] = True
            queued = jid in self.queue
            if queued:
                self.queue.remove(jid)
            loop = self.loop if self.running_id == jid else None
        if queued:
            self._set(jid, state="cancelled", finished_at=time.time())
        # planning: the planner drops it when done; running: the loop ramps to zero and stops
        if loop is not None:
            loop.cancel()  # the runner ramps to zero and records the job as cancelled
        return self.public(jid)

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
            self._set(jid, state="planning")
            try:
                s = self._setup(jid)
                t0 = time.perf_counter()
                table = self.pool.submit(_plan_in_worker, self.jobs[jid]["job"]).result()
                plan_s = time.perf_counter() - t0
            except Exception as exc:  # noqa: BLE001 - a job that cannot be planned fails alone
                self._set(jid, state="failed", finished_at=time.time(), **error_body(exc))
                continue
            with self.lock:
                if self.jobs[jid].get("cancel"):
                    cancelled = True
                else:
                    cancelled = False
                    self.ready.append((jid, s, table, plan_s))
                    self.lock.notify_all()
            if cancelled:
                self._set(jid, state="cancelled", finished_at=time.time())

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
            self._run_one(jid, s, table, plan_s)
            with self.lock:
                self.running_id = None
                self.loop = None
                self.lock.notify_all()

    def _run_one(self, jid: str, s: RunSetup, table, plan_s: float) -> None:
        final = self.results / jid
        partial = self.results / f".{jid}.partial"
        shutil.rmtree(partial, ignore_errors=True)
        self._set(jid, state="running", started_at=time.time())
        telemetry = None
        if self.settings.rrd:
            from scanctl.runtime.telemetry import RerunTelemetry

            telemetry = RerunTelemetry(partial / "run.rrd", design=s.design)
        stop_state = threading.Event()
        last = [0.0]

        def on_loop(loop) -> None:
            with self.lock:
                self.loop = loop
                self.jobs[jid]["first_tick_at"] = time.time()  # the loop starts right after this
                cancel = self.jobs[jid].get("cancel")
            if cancel:
                loop.cancel()
            if self.settings.state_hz > 0:
                threading.Thread(target=self._stream_state, args=(jid, loop, stop_state),
                                 name="state", daemon=True).start()

        def progress(n: int, N: int) -> None:
            now = time.perf_counter()
            if now - last[0] >= 0.2:
                last[0] = now
                self._set(jid, progress=round(n / N, 4))

        try:
            m = execute(s, table, plan_s, self.driver_factory, results_dir=partial, telemetry=telemetry,
                        on_loop=on_loop, progress=progress)
        except Exception as exc:  # noqa: BLE001 - the daemon outlives any one job
            stop_state.set()
            shutil.rmtree(partial, ignore_errors=True)
            self._set(jid, state="failed", finished_at=time.time(), **error_body(exc))
            return
        stop_state.set()
        partial.rename(final)  # the whole result directory appears at once
        m["result_path"] = str(final)
        if m["state"] == "faulted":
            state, err = "failed", m["error"]
        elif m["reason"] in ("cancelled", "interrupted"):
            state, err = "cancelled", None
        else:
            state, err = "done", None
        self._set(jid, state=state, error=err, progress=round(m["ticks"] / max(m["ticks_planned"], 1), 4),
                  metrics=_metrics_summary(m), result=str(final), finished_at=time.time())

    def _stream_state(self, jid: str, loop, stop: threading.Event) -> None:
        """Latest sample of the running job, ``state_hz`` times a second."""
        period = 1.0 / self.settings.state_hz
        while not stop.wait(period):
            rec = loop.rec
            n = rec.n - 1
            if n < 0:
                continue
            msg = {"job_id": jid, "tick": n, "t": float(rec.t[n]),
                   "w_ref": rec.w_ref[n].tolist(), "w": rec.w[n].tolist(),
                   "u_ff": rec.u_ff[n].tolist(), "u_fb": rec.u_fb[n].tolist(), "u": rec.u[n].tolist()}
            try:
                self.state_pub.put(json.dumps(msg))
            except Exception:  # noqa: BLE001
                return

    # ----- lifecycle -----------------------------------------------------------------------

    def stop(self) -> None:
        self.stopping.set()
        with self.lock:
            loop = self.loop
            self.lock.notify_all()
        if loop is not None:
            loop.cancel()

    def wait(self) -> None:
        for t in self.threads:
            while t.is_alive():
                t.join(0.2)

    def close(self) -> None:
        self.stop()
        self.wait()
        try:
            self.token.undeclare()
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.journal.close()


_WORKER: dict[str, Any] = {}


def _planner_init(scanner: ScannerConfig, daemon_pid: int) -> None:
    _WORKER["scanner"] = scanner
    _WORKER["design"] = scanner.design_model()
    threading.Thread(target=_exit_with_daemon, args=(daemon_pid,), name="orphan-watch",
                     daemon=True).start()


def _exit_with_daemon(daemon_pid: int, period_s: float = 0.2) -> None:
    """In the planner process: end it once the daemon is gone (a SIGKILLed daemon cannot shut
    its pool down, and a spawned worker would otherwise live on as an orphan)."""
    while os.getppid() == daemon_pid:
        time.sleep(period_s)
    os._exit(0)


def _plan_in_worker(job: dict[str, Any] | None):
    """In the planner process: the table of a job (None: just warm up)."""
    if job is None:
        return None
    return plan(parse_job(job), _WORKER["scanner"], _WORKER["design"])


def _metrics_summary(m: dict[str, Any]) -> dict[str, Any]:
    keys = ("mode", "ticks", "ticks_planned", "ticks_per_s", "rms_error_m", "max_error_m", "overruns",
            "lateness_us", "u_ff_rms_v", "u_fb_rms_v", "clamps", "reason", "error")
    return {k: m.get(k) for k in keys}


def serve(d: Daemon) -> int:
    """Run until SIGTERM or SIGINT; the running job (if any) ramps to zero."""
    def handler(signum, frame):
        log.info("signal %d: stopping", signum)
        d.stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    d.start()
    print(json.dumps({"ready": True, "scanner": d.scanner.name, "listen": list(d.settings.listen)}),
          flush=True)
    try:
        while not d.stopping.is_set():
            d.stopping.wait(0.5)
    finally:
        d.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: scanctl daemon")
