"""The fixed-period control loop (paper Fig. 3, §4).

One cycle every period Ts, in this order: **read** (driver) → **update** (reference from the
table, error, PI + damping, saturation with anti-windup) → **write** (driver) → record.
Lifecycle ``configured → armed → running → stopped | faulted``; every stop (end, cancel,
fault, Ctrl-C, the supervisor) ramps the outputs to zero. After each tick is recorded, the
supervisor (:mod:`scanctl.runtime.supervisor`, when given) checks it and may stop the loop.
All per-tick storage is allocated in :meth:`arm`;
the garbage collector is frozen while the job runs.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from drivers.base import Driver, DriverError, DriverLimit
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.config.loop import LoopSettings
from scanctl.feedback.laws import AxisController
from scanctl.runtime.supervisor import Supervised, Supervisor

__all__ = ["State", "Recording", "RunOutcome", "apply_sched",
           "restore_sched", "ControlLoop", "WATCH_S"]

log = logging.getLogger(__name__)

WATCH_S = 20e-3  # real time: the caller's thread looks at the compiled run this often (progress, cancel)


class State(StrEnum):
    CONFIGURED = "configured"
    ARMED = "armed"
    RUNNING = "running"
    STOPPED = "stopped"
    FAULTED = "faulted"


@dataclass
class Recording:
    """Per-tick channels, preallocated for the job plus the final ramp."""

    t: np.ndarray
    w_ref: np.ndarray
    w: np.ndarray
    u_ff: np.ndarray
    u_fb: np.ndarray
    u: np.ndarray
    lateness: np.ndarray
    n: int = 0  # ticks recorded so far

    @classmethod
    def allocate(cls, ticks: int) -> Recording:
        z2 = lambda: np.zeros((ticks, 2))  # noqa: E731
        return cls(np.zeros(ticks), z2(), z2(), z2(), z2(), z2(), np.zeros(ticks))

    def trimmed(self) -> dict[str, np.ndarray]:
        n = self.n
        return {k: getattr(self, k)[:n] for k in ("t", "w_ref", "w", "u_ff", "u_fb", "u", "lateness")}


@dataclass
class RunOutcome:
    state: State
    reason: str  # done | cancelled | interrupted | fault: ...
    ticks: int  # ticks of the job proper (without the ramp)
    elapsed_s: float
    overruns: int
    clamps: int
    error: str | None = None
    sched: dict = field(default_factory=dict)
    supervisor: dict | None = None  # the supervisor's stop: rule, axis, tick, message; None: it did not fire
    plant_timing: dict | None = None  # a plant process's own lateness/overruns (realtime), from the driver


def apply_sched(s: LoopSettings) -> tuple[dict, dict]:
    """CPU affinity and SCHED_FIFO for the calling thread when permitted.

    Returns what was applied (for the metrics) and what to restore afterwards.
    """
    out: dict = {"cpu": None, "fifo_priority": None}
    restore: dict = {}
    if s.cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            restore["affinity"] = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {s.cpu})
            out["cpu"] = s.cpu
        except OSError as exc:
            out["cpu_error"] = str(exc)
    if s.fifo_priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            restore["policy"] = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.fifo_priority))
            out["fifo_priority"] = s.fifo_priority
            out.update(_rt_throttle())
        except OSError as exc:
            out["fifo_error"] = str(exc)
    if s.clock == "realtime" and s.mlock:
        out.update(_mlockall(restore))
    return out, restore


MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux
RT_RUNTIME = "/proc/sys/kernel/sched_rt_runtime_us"


def _rt_throttle() -> dict:
    """The kernel's realtime throttling, for the metrics (``rt_runtime_us``, -1: off). On (the
    default, 950000 of each 1000000 µs), a SCHED_FIFO loop that busy-waits is stopped for 50 ms
    after 0.95 s of running: measured, a 46.5 ms stall 1 s into a 50 kHz identification."""
    try:
        with open(RT_RUNTIME) as f:
            us = int(f.read().strip())
    except (OSError, ValueError):
        return {}
    if us >= 0:
        log.warning("loop: SCHED_FIFO with the kernel's realtime throttling on (%s = %d): a busy-waiting "
                    "loop is stopped for a while after each %.2f s of running; -1 turns it off "
                    "(docs/realtime.md)", RT_RUNTIME, us, us * 1e-6)
    return {"rt_runtime_us": us}


def _mlockall(restore: dict) -> dict:
    """Lock the process's pages in RAM (``mlockall(MCL_CURRENT | MCL_FUTURE)``) so no tick waits for
    a page fault; needs CAP_IPC_LOCK or a large enough ``ulimit -l``. Returns the metrics' part."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            return {"mlock": False, "mlock_error": os.strerror(err)}
    except (OSError, AttributeError) as exc:
        return {"mlock": False, "mlock_error": str(exc)}
    restore["munlock"] = libc
    return {"mlock": True}


def restore_sched(restore: dict, memory: bool = True) -> None:
    """Undo :func:`apply_sched` for the calling thread (and, with ``memory``, the process's lock)."""
    try:
        if "affinity" in restore:
            os.sched_setaffinity(0, restore["affinity"])
        if "policy" in restore:
            os.sched_setscheduler(0, *restore["policy"])
        if memory and "munlock" in restore:
            restore["munlock"].munlockall()
    except OSError:
        pass


class ControlLoop:
    """Plays a feedforward table against a driver with the feedback of ``mode``.

    Parameters
    ----------
    driver : the backend (already constructed, not yet open).
    Ts : the period (s).
    u_ff, w_ref : (N, 2) feedforward voltage and reference the loop plays and tracks (the
        caller picks them for the mode: u_unc / u_ff / zeros and w_ref / w_des).
    feedback : close the PI + damping loops (``feedback`` and ``2dof`` modes).
    controller : the controller of each axis.
    settings : clock, stop ramp, overrun policy, scheduling.
    axes : with feedback, the axes whose loop is closed (the other plays its feedforward alone).
    supervisor : checks every tick (:class:`scanctl.runtime.supervisor.Supervisor`) and stops the
        loop, faulted and ramped, when the loop is not the one its design predicted; ``None``: none.
    """

    def __init__(self, driver: Driver, Ts: float, u_ff: np.ndarray, w_ref: np.ndarray,
                 feedback: bool, controller: ControllerSettings, settings: LoopSettings,
                 supervisor: Supervisor | None = None, axes: tuple[bool, bool] = (True, True)):
        self.driver = driver
        self.Ts = float(Ts)
        self.u_ff = np.ascontiguousarray(u_ff, float)
        self.w_ref = np.ascontiguousarray(w_ref, float)
        self.feedback = feedback
        self.controller = controller
        self.settings = settings
        self.supervisor = supervisor
        self.axes = (bool(axes[0]), bool(axes[1]))
        self.state = State.CONFIGURED
        self.cancel_event = threading.Event()
        self._flags = np.zeros(1, np.uint8)  # the cancel request, as the compiled ticks see it
        self.interrupted = False
        self.rec: Recording | None = None
        self._compiled = None

    @property
    def max_sample_age_s(self) -> float:
        """The oldest a measurement may be when the loop uses it (realtime), s."""
        age = self.settings.max_sample_age_s
        return 2.0 * self.Ts if age is None else float(age)

    def arm(self) -> None:
        if self.state is not State.CONFIGURED:
            raise RuntimeError(f"arm() in state {self.state.value}")
        N = self.u_ff.shape[0]
        self.n_ramp = max(1, int(round(self.settings.ramp_s / self.Ts)))
        self.rec = Recording.allocate(N + self.n_ramp + 1)
        if self.supervisor is not None:
            self.supervisor.reset()
            self.supervisor.bind(self.rec.u_fb)
        # modes without feedback never build (or check) a controller: its filters may not even
        # exist at this rate (a notch above Nyquist)
        self.cx = AxisController(self.controller, self.Ts) if self.feedback else None
        self.cy = AxisController(self.controller, self.Ts) if self.feedback else None
        self.driver.prepare(N + self.n_ramp + 1)
        self.driver.wall_clock(self.settings.clock == "realtime")
        self.driver.open()
        served = self.driver.min_period_s
        if self.settings.clock == "realtime" and served is not None and self.Ts < served:
            self.driver.close()  # nothing was written: the outputs never left 0 V
            raise ConfigError("control.rate_hz", (
                f"{1 / self.Ts:g} Hz (a {self.Ts * 1e6:.0f} µs period) is faster than the backend serves "
                f"in real time: its measured round trip is {served * 1e6:.0f} µs (90th percentile), so "
                f"at most {1 / served:.0f} Hz; use a lower rate or the lockstep clock"))
        self._warm()
        if self._compiled is None:  # the Python tick reads the tables as lists (a third of ndarray[n])
            self._uff, self._ref = self.u_ff.tolist(), self.w_ref.tolist()
        self.state = State.ARMED

    def _warm(self) -> None:
        """Load the compiled tick (compiled once per machine, then cached) before the clock starts, so
        the first tick costs what the others do."""
        from scanctl.runtime import kernel

        if kernel.eligible(self):
            self._compiled = kernel.Compiled(self, self._flags)
            self._compiled.warm()
            return
        from scanctl.runtime import kernel_shm  # the plant process over shared memory

        if kernel_shm.eligible(self):
            self._compiled = kernel_shm.Compiled(self, self._flags)
            self._compiled.warm()
            return
        kernel.warm_parts(self)

    def cancel(self) -> None:
        self.cancel_event.set()
        self._flags[0] = 1

    def run(self, progress: Callable[[int, int], None] | None = None) -> RunOutcome:
        if self.state is not State.ARMED:
            raise RuntimeError(f"run() in state {self.state.value}")
        sched, restore = apply_sched(self.settings)
        self._sched_restore = restore
        # Ctrl-C becomes a stop request checked between ticks, so it can never land half way
        # through a tick or during the ramp to zero (only possible from the main thread)
        old_handler = None
        if threading.current_thread() is threading.main_thread():
            old_handler = signal.signal(signal.SIGINT, self._on_sigint)
        gc.collect()
        gc.freeze()
        gc.disable()
        self.state = State.RUNNING
        try:
            outcome = self._cycle(progress)
        finally:
            gc.enable()
            gc.unfreeze()
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
            restore_sched(restore)
        outcome.sched = sched
        return outcome

    def interrupt(self) -> None:
        """Stop as Ctrl-C does (reason ``interrupted``): at the next tick, ramped to zero."""
        self.interrupted = True
        self.cancel_event.set()
        self._flags[0] = 1

    def _on_sigint(self, signum, frame) -> None:
        self.interrupt()

    def _cycle(self, progress) -> RunOutcome:
        supervised = None
        overruns = [0]
        reason, error, driver_lost = "done", None, False
        perf = time.perf_counter
        t0 = self._t0 = perf()
        try:
            if self._compiled is not None:
                reason = self._ticks_compiled(progress, overruns)
            else:
                reason = self._ticks_python(progress, overruns)
        except KeyboardInterrupt:
            reason = "interrupted"
        except Supervised as exc:  # not the loop its design predicted: stopped, faulted, ramped
            reason, error = "fault", str(exc)
            supervised = {"rule": exc.rule, "axis": exc.axis, "tick": exc.tick, "message": str(exc)}
        except (_Overrun, _Stale) as exc:  # the loop cannot keep its period: the loop check no longer holds
            reason, error = "fault", str(exc)
        except DriverLimit as exc:  # a non-finite command: the driver refused it, and is fine
            reason, error = "fault", str(exc)
        except DriverError as exc:  # the backend is lost or faulted
            reason, error, driver_lost = "fault", str(exc), True
        elapsed = perf() - t0
        ticks = n = self.rec.n
        self.ramp_ticks = self._ramp_down(n, driver_lost)
        self.state = State.FAULTED if error else State.STOPPED
        return RunOutcome(self.state, reason, ticks, elapsed, overruns[0], self.driver.clamps, error,
                          supervisor=supervised)

    def _stop_reason(self) -> str:
        return "interrupted" if self.interrupted else "cancelled"

    def _ticks_compiled(self, progress, overruns: list) -> str:
        """The job's ticks in compiled chunks (:mod:`scanctl.runtime.kernel`), back in Python at each
        progress mark and every ``CHUNK`` ticks (``CHUNK_S`` of them in real time; Ctrl-C's handler
        runs there)."""
        from scanctl.runtime import kernel

        k = self._compiled
        N = self.u_ff.shape[0]
        step_progress = max(1, N // 20)
        k.start()
        status, n = kernel.GO, 0
        try:
            if k.realtime:
                status = self._watch_compiled(k, progress, step_progress)
            else:
                while n < N:
                    stop = min(N, n + kernel.CHUNK, (n // step_progress + 1) * step_progress)
                    status = k.run(stop)
                    n = int(k.io[0])
                    if status != kernel.GO:
                        break
                    if self.cancel_event.is_set():
                        status = kernel.CANCELLED
                        break
                    if progress is not None and n % step_progress == 0:
                        k.sync()
                        progress(n, N)
        finally:
            n = k.sync()
            overruns[0] = k.overruns[0]
        f = k.fio.tolist()
        if status == kernel.OVERRUN:
            raise _Overrun(*k.overruns)
        if status == kernel.STALE:
            raise _Stale(_stale_message(n, f[6], self.max_sample_age_s))
        if status == kernel.SUPERVISED:
            self.supervisor.fire(int(k.io[2]), n - 1, f[6], f[7], f[8], f[9])
        if status == kernel.NOT_FINITE:
            raise DriverLimit(f"non-finite command ({f[6]}, {f[7]}) at tick {n}")
        return self._stop_reason() if status == kernel.CANCELLED else "done"

    def _watch_compiled(self, k, progress, step_progress: int) -> int:
        """Real time: the whole run in one compiled call on a thread of its own (its clock starts
        there, and no Python runs between its ticks); this thread watches it every
        :data:`WATCH_S`: the tick reached (``rec.n``, so live telemetry follows), the progress marks
        in order, a cancel or Ctrl-C (the handler runs here) passed on as the cancel flag.
        The new thread inherits the CPU and the SCHED_FIFO priority of this one, which then goes
        back to its own, and off ``loop.cpu``, so that it never competes with the ticks for their core."""
        N = self.u_ff.shape[0]
        done: list = []

        def ticks() -> None:
            try:
                done.append(k.run(N))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                done.append(exc)

        worker = threading.Thread(target=ticks, name="scanctl-ticks", daemon=True)
        worker.start()
        restore_sched(self._sched_restore, memory=False)
        cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        _leave_core(self.settings.cpu)
        mark, alive = step_progress, True
        try:
            while alive:
                worker.join(WATCH_S)
                alive = worker.is_alive()
                self.rec.n = n = int(k.io[0])
                if self.cancel_event.is_set():
                    self._flags[0] = 1
                while progress is not None and mark <= n:
                    progress(mark, N)
                    mark += step_progress
        finally:  # whatever raised here (a progress hook), the ticks stop before anything else runs
            if worker.is_alive():
                self._flags[0] = 1
                worker.join()
            if cores is not None:  # the ramp may run on the loop's core again
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(0, cores)
        self._t0 = float(k.clock[0])  # the ramp's deadlines follow the run's own clock
        if isinstance(done[0], BaseException):
            raise done[0]
        return done[0]

    def _ticks_python(self, progress, overruns: list) -> str:
        """The job's ticks one Python iteration each, for a driver that is Python: the same compiled
        law (:meth:`AxisController.update`) and supervisor check, the driver's read and write."""
        drv, rec, Ts = self.driver, self.rec, self.Ts
        N = len(self._uff)
        uff, ref = self._uff, self._ref
        cx, cy = self.cx, self.cy
        fb = self.feedback
        fbx, fby = self.axes
        realtime = self.settings.clock == "realtime"
        cancel = self.cancel_event
        sup = self.supervisor
        if realtime:
            self._t0 = _first_deadline(drv, Ts, self._t0)
        pace = _Pacer(self.settings, Ts, self._t0, self.max_sample_age_s, overruns) if realtime else None
        if realtime and hasattr(drv, "sample_clock"):  # a converter clocked by the loop's period
            drv.sample_clock(self._t0)
        # flat memoryviews: storing a Python float through them costs a third of ndarray[n, i]
        r_t, r_late = memoryview(rec.t), memoryview(rec.lateness)
        r_ref, r_w, r_ff, r_fb, r_u = (memoryview(a.reshape(-1))
                                       for a in (rec.w_ref, rec.w, rec.u_ff, rec.u_fb, rec.u))
        step_progress = max(1, N // 20)
        sat_x = sat_y = 0.0
        n = 0
        while n < N:
            if pace is not None:
                r_late[n] = lag = pace.wait(n)
                if lag > Ts and sup is not None:  # the supervisor's envelope rules hold a while
                    sup.late(n)
            # read
            wx, wy = drv.read(n)
            if pace is not None:
                pace.check_age(n, drv.sample_time_s)
            # update
            rx, ry = ref[n]
            fx, fy = uff[n]
            if fb:
                bx = cx.update(rx - wx, sat_x) if fbx else 0.0
                by = cy.update(ry - wy, sat_y) if fby else 0.0
            else:
                bx = by = 0.0
            ux, uy = fx + bx, fy + by
            # write
            sx, sy = drv.write(n, ux, uy)
            sat_x = 0.0 if sx == ux else (1.0 if ux > sx else -1.0)
            sat_y = 0.0 if sy == uy else (1.0 if uy > sy else -1.0)
            # record
            r_t[n] = n * Ts
            k = 2 * n
            r_ref[k], r_ref[k + 1] = rx, ry
            r_w[k], r_w[k + 1] = wx, wy
            r_ff[k], r_ff[k + 1] = fx, fy
            r_fb[k], r_fb[k + 1] = bx, by
            r_u[k], r_u[k + 1] = sx, sy
            n += 1
            rec.n = n
            if sup is not None:  # raises Supervised: stopped, the tick recorded
                sup.tick(n - 1, wx, wy, bx, by, sx != ux, sy != uy)
            if cancel.is_set():
                return self._stop_reason()
            if progress is not None and n % step_progress == 0:
                progress(n, N)
        return "done"

    def _ramp_down(self, n: int, driver_lost: bool) -> int:
        """Ramp the last command linearly to zero over ``ramp_s``, one tick per period (paced by
        the wall clock in realtime), on every stop the driver survived: the end, a cancel, Ctrl-C
        and a fault of the loop itself. A lost driver gets one zero command (if it still takes
        one), and the plant's own watchdog does the rest. Returns the ramp ticks recorded."""
        drv, rec, Ts = self.driver, self.rec, self.Ts
        ux0, uy0 = drv.last_command
        realtime = self.settings.clock == "realtime"
        perf = time.perf_counter
        start = n
        try:
            if driver_lost:
                drv.write(n, 0.0, 0.0)
            else:
                for k in range(1, self.n_ramp + 1):
                    if realtime:
                        deadline = self._t0 + n * Ts
                        while perf() < deadline:
                            pass
                    a = 1.0 - k / self.n_ramp
                    wx, wy = drv.read(n)
                    sx, sy = drv.write(n, a * ux0, a * uy0)
                    rec.t[n] = n * Ts
                    rec.w[n] = wx, wy
                    rec.u[n] = sx, sy
                    n += 1
                    rec.n = n
        except DriverError:
            try:  # the backend went away during the ramp: one zero command, then its watchdog
                drv.write(n, 0.0, 0.0)
            except DriverError:
                pass
        finally:
            try:
                drv.close()
            except DriverError:
                pass
        return n - start


SAMPLE_LAG = 0.1  # of a period (at least): where the loop's deadlines sit after a backend's sample edges


def sample_lag(drv: Driver, Ts: float) -> float:
    """How long after a backend's sample edge (``sample_clock_t0_s + k Ts``) the loop's deadlines
    sit: the time a sample takes to reach the loop (half the round trip the backend measured at
    open, ``min_period_s``), at least :data:`SAMPLE_LAG` of a period, within one period."""
    lag = max(SAMPLE_LAG * Ts, 0.5 * (drv.min_period_s or 0.0))
    return lag - math.floor(lag / Ts) * Ts


def _first_deadline(drv: Driver, Ts: float, t: float) -> float:
    """Tick 0's deadline from time ``t`` on: ``t``, or for a backend with a sample clock of its own
    (``sample_clock_t0_s``) just after its next edge, by :func:`sample_lag`, so that every tick
    reads the sample of the edge just before it, the same delay each tick. Without it the phase
    between the two clocks is wherever the run happened to start: up to a period of delay more,
    different every run."""
    e0 = drv.sample_clock_t0_s
    if e0 is None:
        return t
    lag = sample_lag(drv, Ts)
    return e0 + math.ceil((t - e0 - lag) / Ts) * Ts + lag


def _leave_core(cpu: int | None) -> None:
    """Keep the calling thread off the loop's core ``cpu`` (when there is another to run on)."""
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return
    try:
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            os.sched_setaffinity(0, others)
    except OSError:
        pass


class _Overrun(Exception):
    """The realtime loop fell behind its period past the overrun policy's limits."""

    def __init__(self, total: int, run: int, late_s: float):
        super().__init__(f"overrun policy: {total} ticks later than one period, {run} in a row "
                         f"(the last {late_s * 1e3:.3f} ms late): the loop cannot keep this rate, and the "
                         f"closed-loop check assumed it would")


class _Stale(Exception):
    """The measurement the driver returned is older than the loop allows."""


class _Pacer:
    """Realtime pacing of the Python tick: sleep, then spin to each deadline; the overrun policy;
    the age of each measurement."""

    def __init__(self, s: LoopSettings, Ts: float, t0: float, max_age_s: float, overruns: list):
        self.Ts, self.t0, self.spin = Ts, t0, s.spin_s
        self.fault = s.overrun_policy == "fault"
        self.max_total, self.max_run = s.max_overruns, s.max_consecutive_overruns
        self.max_age = max_age_s
        self.overruns, self.run = overruns, 0

    def wait(self, n: int) -> float:
        """Wait for tick ``n``'s deadline; its lateness (s). Raises :class:`_Overrun` past the policy."""
        perf = time.perf_counter
        deadline = self.t0 + n * self.Ts
        now = perf()
        if deadline - now > self.spin:
            time.sleep(deadline - now - self.spin)
        while perf() < deadline:
            pass
        late = perf() - deadline
        if late > self.Ts:
            self.overruns[0] += 1
            self.run += 1
            if self.fault and (self.overruns[0] > self.max_total or self.run > self.max_run):
                raise _Overrun(self.overruns[0], self.run, late)
        else:
            self.run = 0
        return late

    def check_age(self, n: int, sample_time_s: float | None) -> None:
        """Raise :class:`_Stale` when the measurement of tick ``n`` was taken more than the allowed
        age ago (a driver that does not stamp its samples, ``None``, is not checked)."""
        if sample_time_s is None:
            return
        age = time.perf_counter() - sample_time_s
        if age > self.max_age:
            raise _Stale(_stale_message(n, age, self.max_age))


def _stale_message(n: int, age: float, max_age: float) -> str:
    return (f"stale measurement at tick {n}: taken {age * 1e6:.0f} µs before it was used, more than "
            f"loop.max_sample_age_s = {max_age * 1e6:.0f} µs: the loop would close on where the tube was, "
            f"not where it is")
