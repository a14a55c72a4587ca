"""The driver contract as a runnable suite: what the loop's safety rests on, rule by rule.

``scanctl driver check <kind>`` runs it against any installed driver kind; the project's tests
run it on every shipped backend and on a deliberately broken driver, one rule at a time. Each
rule has a name; a failing rule says its name and why; a rule that does not apply to a driver
(an in-process plant has no watchdog) is skipped with the reason.

The rules
---------
channels      ``info`` is two V outputs and two m inputs at the scanner's range and gain, and
              ``info.mismatch`` names the field when the scanner's range or gain differs.
clamp         a command beyond ±limit is clamped to it, counted, and returned as what was sent;
              one within is sent unchanged and not counted.
slew          a driver that declares ``slew_v_per_s`` limits each step to it (counted as a clamp);
              one that does not sends in-range steps unchanged (the loop's anti-windup reads
              any difference between what it asked and what was sent as saturation).
non_finite    a NaN or infinite command raises :class:`DriverLimit` before it reaches the
              backend, the last command stays, and the driver goes on serving.
stop_end, stop_cancel, stop_fault, stop_interrupt
              a short loop against the driver, stopped at its end, by a cancel, by a fault (a
              non-finite command mid-run) and by Ctrl-C: each ramps the outputs linearly to
              exactly 0 V from the last command (no jump), and closes the driver.
watchdog      a real-time backend declares ``watchdog_s`` and, when commands stop for that long,
              drives 0 V by itself (read back from the backend).
min_period    ``min_period_s`` is declared (``None`` or a positive time) once open, and a
              real-time loop faster than it is refused before any voltage.
stale         a driver that stamps its samples (``sample_time_s``) stamps each new one with the
              ``time.perf_counter()`` time it was taken: never in the future, never older than the
              driver's open, never going back, newer for each new lockstep tick.
errors        a backend that misbehaves or goes away raises :class:`DriverFault` or
              :class:`DriverTimeout` from ``read``/``write`` (the loop's fault path: it ramps or
              zeroes), never another exception (which would leave the loop without its ramp).

The loop itself is not imported here (this package sits below the controller): the caller
gives a :class:`CheckSetup` whose ``run_loop`` runs the project's ``ControlLoop``.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .base import ChannelInfo, Driver, DriverError, DriverFault, DriverLimit, DriverTimeout
from .registry import DriverContext, DriverKind

__all__ = ["RULES", "RuleFailed", "RuleSkipped", "LoopRun", "CheckSetup", "check", "rule_names"]


class RuleFailed(AssertionError):
    """A rule of the contract does not hold (the message says why)."""


class RuleSkipped(Exception):
    """A rule does not apply to this driver (the message says why)."""


@dataclass
class LoopRun:
    """What a short loop run against the driver gave: the outcome and the commands it recorded."""

    reason: str  # done | cancelled | interrupted | fault
    state: str
    error: str | None
    ticks: int  # ticks of the job proper
    n_ramp: int  # the ramp's planned ticks
    u: np.ndarray  # (ticks + ramp, 2) the commands sent, the ramp included
    driver: Driver


@dataclass
class CheckSetup:
    """What the suite needs to check one kind.

    Parameters
    ----------
    name : the kind's name.
    kind : the kind.
    context : the context its drivers are built from (the scanner's range, gain, period, clock).
    make : ``make(clock) -> Driver``: a fresh driver on ``lockstep`` or ``realtime`` at the
        context's period.
    run_loop : ``run_loop(make, u_ff, Ts, clock, on_progress)`` runs a feedforward loop of period
        ``Ts`` over a fresh driver ``make(clock)`` and returns a :class:`LoopRun`;
        ``on_progress(loop, n)`` is called about every 5 % of the table (it may cancel or
        interrupt the loop); a refused ``arm`` raises.
    """

    name: str
    kind: DriverKind
    context: DriverContext
    make: Callable[[str], Driver]
    run_loop: Callable[..., LoopRun]


def _fail(cond: bool, msg: str) -> None:
    if not cond:
        raise RuleFailed(msg)


class _Steps:
    """Read then write, tick by tick, as the loop does (lockstep backends need the order)."""

    def __init__(self, drv: Driver):
        self.drv, self.n = drv, 0

    def step(self, ux: float, uy: float) -> tuple[float, float]:
        self.drv.read(self.n)
        sent = self.drv.write(self.n, ux, uy)
        self.n += 1
        return sent


class _Open:
    """A fresh driver, opened, closed on the way out (a close that raises is a failure)."""

    def __init__(self, cs: CheckSetup, clock: str | None = None):
        self.cs, self.clock = cs, clock or cs.context.clock
        self.drv: Driver | None = None

    def __enter__(self) -> Driver:
        if self.drv is None:
            self.drv = self.cs.make(self.clock)
            self.drv.prepare(4096)
            self.drv.open()
        return self.drv

    def __exit__(self, *exc) -> None:
        try:
            self.drv.close()
        except DriverError:
            pass


# ----- the rules -----------------------------------------------------------------------------------

def rule_channels(cs: CheckSetup) -> None:
    c = cs.context
    drv = cs.make(c.clock)
    info = getattr(drv, "info", None)
    _fail(isinstance(info, ChannelInfo), f"driver.info must be a drivers.base.ChannelInfo, got {info!r}")
    _fail(len(info.outputs) == 2 and len(info.inputs) == 2,
          "two outputs (u_x, u_y) and two inputs (w_x, w_y)")
    bad = info.mismatch(c.limit_v, c.amp_gain)
    _fail(bad is None, f"the channels disagree with the scanner: {bad}")
    _fail(abs(drv.limit_v - c.limit_v) <= 1e-12 * c.limit_v,
          f"driver.limit_v is {drv.limit_v:g} V, the scanner's command range is ±{c.limit_v:g} V")
    wrong = info.mismatch(1.5 * c.limit_v, c.amp_gain)
    _fail(wrong is not None and wrong[0] == "amplifier.limit_v",
          f"mismatch() must name amplifier.limit_v for a scanner with another range, said {wrong}")
    wrong = info.mismatch(c.limit_v, 1.5 * c.amp_gain)
    _fail(wrong is not None and wrong[0] == "dac.amp_gain",
          f"mismatch() must name dac.amp_gain for a scanner with another gain, said {wrong}")


def rule_clamp(cs: CheckSetup) -> None:
    lim = cs.context.limit_v
    with _Open(cs) as drv:
        st = _Steps(drv)
        st.step(0.0, 0.0)
        c0 = drv.clamps
        sent = st.step(0.25 * lim, -0.25 * lim)
        _fail(sent == (0.25 * lim, -0.25 * lim) and drv.clamps == c0,
              f"a command within range must be sent unchanged and not counted: sent {sent}, "
              f"{drv.clamps - c0} clamps")
        sent = st.step(2.0 * lim, -3.0 * lim)
        _fail(sent == (lim, -lim), f"(+2, -3)×limit must be sent as ±{lim:g} V, was {sent}")
        _fail(drv.clamps == c0 + 2, f"two clamped channels must count 2 clamps, counted {drv.clamps - c0}")
        _fail(tuple(drv.last_command) == (lim, -lim),
              f"last_command must be what was sent, is {drv.last_command}")
        c1 = drv.clamps
        sent = st.step(lim, -lim)
        _fail(sent == (lim, -lim) and drv.clamps == c1, "a command exactly at ±limit is sent and not counted")
        st.step(0.0, 0.0)


def rule_slew(cs: CheckSetup) -> None:
    c = cs.context
    lim = c.limit_v
    with _Open(cs) as drv:
        declared = getattr(drv, "slew_v_per_s", None)
        st = _Steps(drv)
        st.step(0.0, 0.0)
        c0 = drv.clamps
        sent = st.step(0.5 * lim, -0.5 * lim)
        if declared is None:
            _fail(sent == (0.5 * lim, -0.5 * lim),
                  f"a step within range was sent as {sent} but the driver declares no slew_v_per_s: a "
                  f"driver that limits the slew says so (the loop reads any change as saturation)")
        else:
            step = float(declared) / c.amp_gain * c.Ts  # commanded volts a tick
            _fail(math.isfinite(step) and step > 0, f"slew_v_per_s must be a positive rate, is {declared!r}")
            want = min(0.5 * lim, step)
            _fail(abs(abs(sent[0]) - want) <= 1e-9 * lim and abs(abs(sent[1]) - want) <= 1e-9 * lim,
                  f"a step of {0.5 * lim:g} V with a slew of {declared:g} V/s (×{c.amp_gain:g}) at "
                  f"{c.Ts * 1e6:g} µs must be sent as ±{want:g} V, was {sent}")
            _fail(want == 0.5 * lim or drv.clamps > c0, "a slew-limited step must be counted as a clamp")
        st.step(0.0, 0.0)


def rule_non_finite(cs: CheckSetup) -> None:
    lim = cs.context.limit_v
    with _Open(cs) as drv:
        st = _Steps(drv)
        st.step(0.1 * lim, 0.0)
        before = tuple(drv.last_command)
        for bad in ((math.nan, 0.0), (0.0, math.inf), (-math.inf, math.nan)):
            drv.read(st.n)
            try:
                drv.write(st.n, *bad)
            except DriverLimit:
                pass
            except Exception as exc:
                raise RuleFailed(f"write{bad} raised {type(exc).__name__}, the loop expects "
                                 f"DriverLimit") from None
            else:
                raise RuleFailed(f"write{bad} was accepted: a non-finite command must raise DriverLimit")
            _fail(tuple(drv.last_command) == before,
                  f"a refused command changed last_command to {drv.last_command}")
            drv.write(st.n, *before)  # the tick is served after all
            st.n += 1
        sent = st.step(0.0, 0.0)
        _fail(sent == (0.0, 0.0), "after a refused command the driver must go on serving")


def _table(cs: CheckSetup, ticks: int) -> np.ndarray:
    """A smooth rise to 0.6 of the range on x and -0.4 on y, then a hold (ends away from 0 V)."""
    s = np.clip(np.arange(ticks) / (ticks / 2), 0.0, 1.0)
    s = s * s * (3 - 2 * s)
    return np.column_stack([0.6 * cs.context.limit_v * s, -0.4 * cs.context.limit_v * s])


def _stop_rule(stop: str) -> Callable[[CheckSetup], None]:
    want = {"end": "done", "cancel": "cancelled", "fault": "fault", "interrupt": "interrupted"}[stop]

    def rule(cs: CheckSetup) -> None:
        ticks = 400
        u_ff = _table(cs, ticks)
        if stop == "fault":
            u_ff[3 * ticks // 4, 0] = math.nan  # the loop's own fault: a non-finite command

        def on_progress(loop, n: int) -> None:
            if n < ticks // 2:
                return
            if stop == "cancel":
                loop.cancel()
            elif stop == "interrupt":  # Ctrl-C itself where the loop can take it, else its path
                if threading.current_thread() is threading.main_thread():
                    signal.raise_signal(signal.SIGINT)
                else:
                    loop.interrupt()

        r = cs.run_loop(cs.make, u_ff, cs.context.Ts, cs.context.clock, on_progress)
        _fail(r.reason == want, f"the loop should have ended {want!r}, it ended {r.reason!r} ({r.error})")
        _check_ramp(r)

    rule.__doc__ = f"stopped by {stop}: a linear ramp to exactly 0 V"
    return rule


def _check_ramp(r: LoopRun) -> None:
    u = r.u
    _fail(len(u) > r.ticks, f"nothing was sent after the stop at tick {r.ticks}: no ramp to 0 V")
    _fail(len(u) - r.ticks == r.n_ramp, f"the ramp took {len(u) - r.ticks} ticks, the loop plans {r.n_ramp}")
    last = u[r.ticks - 1] if r.ticks else np.zeros(2)
    ramp = np.vstack([last, u[r.ticks:]])
    _fail(np.all(u[-1] == 0.0), f"the last command sent was {tuple(u[-1])} V, not 0 V")
    steps = np.abs(np.diff(ramp, axis=0))
    allowed = np.abs(last) / r.n_ramp * (1 + 1e-9) + 1e-15
    _fail(np.all(steps <= allowed), f"the ramp jumped: a step of {steps.max():.3g} V where the ramp from "
                                    f"{tuple(last)} V over {r.n_ramp} ticks allows {allowed.max():.3g} V")
    _fail(tuple(r.driver.last_command) == (0.0, 0.0),
          f"after the stop the driver's last command is {r.driver.last_command}, not (0, 0)")
    _fail(not r.driver.is_open, "the loop closed the driver, but it still says is_open")


def _readback(cs: CheckSetup, drv: Driver) -> Callable[[], tuple[float, float]] | None:
    if cs.kind.output_v is not None:
        return lambda: cs.kind.output_v(drv)
    return getattr(drv, "output_v", None)


def _open_realtime(cs: CheckSetup) -> _Open:
    """A real-time driver; a backend that will not open in real time (a standing lockstep plant)
    skips the rule with its reason, when the scanner's clock is lockstep."""
    o = _Open(cs, "realtime")
    if cs.context.clock == "realtime":
        return o
    try:
        o.__enter__()
    except (DriverError, ValueError) as exc:
        raise RuleSkipped(f"the backend does not open in real time here "
                          f"({type(exc).__name__}: {exc})") from None
    return o


def _poll(get: Callable[[], Any], until: Callable[[Any], bool], bound_s: float,
          every_s: float) -> tuple[Any, float]:
    t0 = time.monotonic()
    v = get()
    while not until(v) and time.monotonic() - t0 < bound_s:
        time.sleep(every_s)
        v = get()
    return v, time.monotonic() - t0


def rule_watchdog(cs: CheckSetup) -> None:
    lim = cs.context.limit_v
    with _open_realtime(cs) as drv:
        wd = cs.kind.watchdog_s(drv) if cs.kind.watchdog_s is not None else getattr(drv, "watchdog_s", None)
        readback = _readback(cs, drv)
        if wd is None:
            _fail(drv.min_period_s is None, "a backend that runs in real time (min_period_s set) must "
                                            "declare watchdog_s and drive 0 V when commands stop")
            raise RuleSkipped("the driver declares no watchdog and no real-time period: its plant advances "
                              "only when written, so nothing moves between commands")
        _fail(isinstance(wd, int | float) and 0 < wd < 60, f"watchdog_s must be a time in s, is {wd!r}")
        if readback is None:
            raise RuleSkipped(f"watchdog_s {wd:g} s is declared, but the driver has no read-back of its "
                              f"outputs (output_v) to see it act")
        cmd = (0.5 * lim, -0.5 * lim)
        drv.write(0, *cmd)
        # the bounds: the watchdog's own time plus what a loaded machine's scheduler may add
        held, _ = _poll(readback, lambda v: tuple(v) == cmd, 2.0, 1e-3)
        _fail(tuple(held) == cmd, f"the backend holds {held} V after a command of {cmd} V")
        held, waited = _poll(readback, lambda v: tuple(v) == (0.0, 0.0), 10 * wd + 1.0, wd / 10)
        _fail(tuple(held) == (0.0, 0.0), f"commands stopped {waited:.2f} s ago (watchdog_s {wd:g} s) and "
                                         f"the outputs still hold {held} V")


def _declared_period(drv: Driver, when: str) -> float | None:
    _fail(hasattr(drv, "min_period_s"), "the driver must declare min_period_s (None: no limit)")
    mp = drv.min_period_s
    _fail(mp is None or (isinstance(mp, int | float) and math.isfinite(mp) and mp > 0),
          f"min_period_s ({when}) must be None or a positive time in s, is {mp!r}")
    return mp


def rule_min_period(cs: CheckSetup) -> None:
    with _Open(cs) as drv:
        mp = _declared_period(drv, cs.context.clock)
    if cs.context.clock != "realtime" and mp is None:
        with _open_realtime(cs) as drv:
            mp = _declared_period(drv, "realtime")
    if mp is None:
        raise RuleSkipped("min_period_s is None: the backend declares no real-time limit (it answers within "
                          "the tick)")
    Ts = mp / 4  # the loop at a quarter of the period the driver (open at the check's rate) declares
    made: list[Driver] = []

    def make(clock: str) -> Driver:
        made.append(cs.make(clock))
        return made[-1]

    try:
        cs.run_loop(make, _table(cs, 50), Ts, "realtime", None)
    except Exception as exc:
        _fail(getattr(exc, "field", None) == "control.rate_hz",
              f"a real-time loop at a quarter of min_period_s ({Ts * 1e6:.3g} µs) must be refused naming "
              f"control.rate_hz, got {type(exc).__name__}: {exc}")
        return
    # a measured period is measured again at every open: a run is right when that open measured one
    # short enough for it
    again = made[-1].min_period_s if made else None
    if again is not None and again <= Ts:
        return
    raise RuleFailed(f"a real-time loop at {Ts * 1e6:.3g} µs ran against a driver that declared "
                     f"{mp * 1e6:.3g} µs as its shortest period")


def rule_stale(cs: CheckSetup) -> None:
    with _Open(cs) as drv:
        t_open = time.perf_counter()
        st = _Steps(drv)
        stamps = []
        for _ in range(6):
            wrote = st.n
            drv.read(st.n)
            now = time.perf_counter()
            ts = getattr(drv, "sample_time_s", None)
            if ts is None:
                raise RuleSkipped("the driver does not stamp its samples (sample_time_s is None): the loop "
                                  "cannot tell a stale measurement from a fresh one")
            _fail(isinstance(ts, float) and math.isfinite(ts), f"sample_time_s must be a float, is {ts!r}")
            _fail(ts <= now, f"the sample of tick {wrote} is stamped {ts - now:.3g} s in the future")
            _fail(ts >= t_open - 1.0,
                  f"the sample of tick {wrote} is stamped {t_open - ts:.3g} s before open")
            if stamps:
                _fail(ts >= stamps[-1], f"sample_time_s went back {stamps[-1] - ts:.3g} s at tick {wrote}")
                _fail(cs.context.clock != "lockstep" or ts > stamps[-1],
                      f"lockstep tick {wrote} is a new sample but kept the stamp of tick {wrote - 1}")
            stamps.append(ts)
            drv.write(st.n, 0.0, 0.0)
            st.n += 1


def _expect_driver_error(what: str, fn: Callable[[], Any]) -> None:
    try:
        fn()
    except (DriverFault, DriverTimeout):
        return
    except Exception as exc:
        raise RuleFailed(f"{what} raised {type(exc).__name__}: {exc}; the loop expects DriverFault or "
                         f"DriverTimeout (anything else leaves it without its ramp)") from None
    raise RuleFailed(f"{what} was served: it must raise DriverFault or DriverTimeout")


def rule_errors(cs: CheckSetup) -> None:
    did = []
    if cs.context.clock == "lockstep":
        with _Open(cs) as drv:
            st = _Steps(drv)
            st.step(0.0, 0.0)
            _expect_driver_error(f"read({st.n + 5}) at tick {st.n} (lockstep, out of turn)",
                                 lambda: drv.read(st.n + 5))
            did.append("out of turn")
    if cs.kind.lose is not None:
        with _Open(cs) as drv:
            st = _Steps(drv)
            st.step(0.0, 0.0)
            cs.kind.lose(drv)
            _expect_driver_error("read/write after the backend was lost",
                                 lambda: [st.step(0.0, 0.0) for _ in range(3)])
        lost = []

        def on_progress(loop, n: int) -> None:
            if n >= 100 and not lost:
                lost.append(n)
                cs.kind.lose(loop.driver)

        r = cs.run_loop(cs.make, _table(cs, 400), cs.context.Ts, cs.context.clock, on_progress)
        _fail(r.reason == "fault" and bool(r.error),
              f"a loop whose backend was lost ended {r.reason!r}, not a fault")
        did.append("lost")
    if not did:
        raise RuleSkipped("a real-time driver without a lose() hook: nothing to provoke an error with")


RULES: dict[str, Callable[[CheckSetup], None]] = {
    "channels": rule_channels,
    "clamp": rule_clamp,
    "slew": rule_slew,
    "non_finite": rule_non_finite,
    "stop_end": _stop_rule("end"),
    "stop_cancel": _stop_rule("cancel"),
    "stop_fault": _stop_rule("fault"),
    "stop_interrupt": _stop_rule("interrupt"),
    "watchdog": rule_watchdog,
    "min_period": rule_min_period,
    "stale": rule_stale,
    "errors": rule_errors,
}


def rule_names() -> list[str]:
    return list(RULES)


def check(cs: CheckSetup, only: list[str] | None = None,
          on_rule: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run the rules (``only``: these) against the kind; one row per rule: ``rule``, ``status``
    (``pass`` | ``fail`` | ``skip``), ``message``, ``seconds``. An exception a rule did not expect
    is that rule's failure, with its type and message."""
    rows = []
    for name in only or RULES:
        t0 = time.perf_counter()
        try:
            RULES[name](cs)
            status, msg = "pass", ""
        except RuleFailed as exc:
            status, msg = "fail", str(exc)
        except RuleSkipped as exc:
            status, msg = "skip", str(exc)
        except KeyboardInterrupt:
            status, msg = "fail", "Ctrl-C reached the check: the loop did not take it as a stop request"
        except Exception as exc:
            status, msg = "fail", f"{type(exc).__name__}: {exc}"
        row = {"rule": name, "status": status, "message": msg, "seconds": time.perf_counter() - t0}
        rows.append(row)
        if on_rule is not None:
            on_rule(row)
    return rows
