"""The daemon's planner process: plans one job at a time, off the daemon's GIL, and can be ended.

A spawned process (never forked: it must not inherit a Zenoh session or threads) loads the
scanner's design model once, then plans the jobs it is sent over a pipe and sends their tables
back. :meth:`PlannerProcess.kill` ends it at once, whatever it is doing (a 100 000-line plan takes
tens of seconds and gigabytes); the plan in progress then raises :class:`PlannerGone`, and
:meth:`PlannerProcess.start` starts a fresh one. The process also ends on its own once its daemon
is gone (a SIGKILLed daemon cannot end it).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from multiprocessing.connection import Connection, wait
from typing import Any

from scanctl.config.job import parse_job
from scanctl.config.scanner import ScannerConfig
from scanctl.planning.planner import plan

log = logging.getLogger(__name__)

__all__ = ["PlannerGone", "PlannerProcess"]


class PlannerGone(RuntimeError):
    """The planner process ended (killed, or crashed) before it answered."""


class PlannerProcess:
    """One planner process for one scanner; :meth:`plan` from one thread, :meth:`kill` from any.

    Parameters
    ----------
    scanner : the scanner config whose design model the plans use.
    """

    def __init__(self, scanner: ScannerConfig):
        self.scanner = scanner
        self._lock = threading.Lock()
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None

    @property
    def alive(self) -> bool:
        """Whether a planner process is running."""
        with self._lock:
            return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        """The planner process's id (``None``: none started)."""
        with self._lock:
            return None if self._proc is None else self._proc.pid

    def start(self) -> None:
        """End the current process (if any), start a fresh one and wait until it is ready
        (its design model loaded); raises what the process raised, or :class:`PlannerGone`."""
        self.close()
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, self.scanner, os.getpid()), name="scanctl-planner",
                           daemon=True)
        proc.start()
        child.close()  # ours closed: the parent sees EOF as soon as the process ends
        with self._lock:
            self._proc, self._conn = proc, parent
        t0 = time.perf_counter()
        ok, value = _receive(proc, parent)
        if not ok:
            self.close()
            raise value
        log.info("planner process %d ready in %.2f s", proc.pid, time.perf_counter() - t0)

    def plan(self, job: dict[str, Any]):
        """The feedforward table of ``job`` (a job dict); raises what planning raised, or
        :class:`PlannerGone` when the process ended first (see :meth:`kill`).

        Parameters
        ----------
        job : the job as :meth:`scanctl.config.job.Job.to_dict` gives it.
        """
        with self._lock:
            proc, conn = self._proc, self._conn
        if proc is None or conn is None or not proc.is_alive():
            raise PlannerGone("the planner process is not running")
        try:
            conn.send(job)
            ok, value = _receive(proc, conn)
        except (EOFError, OSError) as exc:
            raise PlannerGone(f"the planner process ended (exit code {proc.exitcode})") from exc
        if not ok:
            raise value
        return value

    def kill(self) -> None:
        """End the process at once (SIGKILL); a :meth:`plan` waiting on it raises :class:`PlannerGone`."""
        with self._lock:
            proc = self._proc
        if proc is not None and proc.is_alive():
            proc.kill()
            log.info("planner process %d killed", proc.pid)

    def close(self) -> None:
        """End the process (if any) and release it."""
        with self._lock:
            proc, conn = self._proc, self._conn
            self._proc = self._conn = None
        if proc is not None:
            if proc.is_alive():
                proc.kill()
            proc.join()
            proc.close()
        if conn is not None:
            conn.close()


def _receive(proc, conn: Connection) -> tuple[bool, Any]:
    """The next message from the process; :class:`PlannerGone` when it ended without one."""
    while True:
        ready = wait([conn, proc.sentinel])
        if conn in ready or conn.poll(0):
            return conn.recv()  # EOFError when the process died mid-message
        if proc.sentinel in ready:
            raise PlannerGone(f"the planner process ended (exit code {proc.exitcode})")


# ----- in the planner process ----------------------------------------------------------------


def _serve(conn: Connection, scanner: ScannerConfig, daemon_pid: int) -> None:
    threading.Thread(target=_exit_with_daemon, args=(daemon_pid,), name="orphan-watch", daemon=True).start()
    try:
        design = scanner.design_model()
    except Exception as exc:  # noqa: BLE001 - said to the daemon, which refuses to start
        _send(conn, False, exc)
        return
    _send(conn, True, None)  # ready
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return  # the daemon closed the pipe (or died)
        try:
            result = (True, plan(parse_job(job), scanner, design))
        except Exception as exc:  # noqa: BLE001 - a job that cannot be planned fails alone
            result = (False, exc)
        _send(conn, *result)


def _send(conn: Connection, ok: bool, value: Any) -> None:
    try:
        conn.send((ok, value))
    except (EOFError, OSError):
        os._exit(0)  # the daemon is gone
    except Exception as exc:  # noqa: BLE001 - an exception that does not pickle
        conn.send((False, RuntimeError(f"{type(value).__name__}: {value} (unpicklable: {exc})")))


def _exit_with_daemon(daemon_pid: int, period_s: float = 0.2) -> None:
    """End this process once the daemon is gone (a SIGKILLed daemon cannot end it, and a spawned
    process would otherwise live on as an orphan, possibly mid-plan)."""
    while os.getppid() == daemon_pid:
        time.sleep(period_s)
    os._exit(0)
