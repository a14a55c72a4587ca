"""The compiled tick: the whole lockstep cycle of :class:`scanctl.runtime.loop.ControlLoop` against
the in-process plant (:class:`drivers.sim.SimDriver`), with no Python per tick.

One call of :func:`run_ticks` runs ticks ``n .. stop`` of the loop's cycle, in the order the loop
documents: **read** (the plant's output, its sensor noise, the ADC) → **update** (reference and
table, :func:`scanctl.feedback.laws.law_update` per closed axis: PI, damping, notch, terms,
anti-windup) → **write** (the driver's finite check and clamp, the DAC, the amplifier,
:func:`plant_sim.chain.plant_step`) → **record** → the supervisor's :func:`scanctl.runtime.supervisor.check`
→ the cancel flag. The functions it calls are the ones the Python loop calls per tick for any
other driver: one control law, one plant step, one supervisor.

It returns to Python at ``stop`` (every ``CHUNK`` ticks, so Ctrl-C's handler runs and progress is
reported), at a cancel, at a supervisor stop and at a non-finite command, with what happened.

In real time (:func:`run_ticks_rt`) the same tick waits for its deadline (CLOCK_MONOTONIC, the
clock of ``time.perf_counter``, read through ``clock_gettime`` from compiled code; sleep until
``loop.spin_s`` before it, then spin), records its lateness and keeps the overrun policy; the tube
moves over the real intervals between the read and the command's arrival
(:func:`plant_sim.exact_zoh.advance`). The loop calls it once for the whole run, on a thread of its
own (the function holds no GIL), and the clock starts inside it: no Python runs between the
ticks of a real-time run (a call from Python costs 100-200 µs, five to ten 50 kHz periods). It
publishes the tick reached in ``io[0]`` after every tick, for the caller's progress, telemetry
and cancel (``flags``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import types

from plant_sim.chain import adc_step, plant_step, play_step
from plant_sim.exact_zoh import advance, output
from plant_sim.jit import njit
from scanctl.feedback.laws import law_update
from scanctl.runtime.supervisor import check, late

__all__ = ["CHUNK", "GO", "CANCELLED", "SUPERVISED", "NOT_FINITE", "OVERRUN", "STALE", "run_ticks",
           "run_ticks_rt"]

# ticks per call: returning to Python costs ~1 µs, a 4096-tick chunk ~1 ms of compiled work
CHUNK = 4096
GO, CANCELLED, SUPERVISED, NOT_FINITE, OVERRUN, STALE = 0, 1, 2, 3, 4, 5


@njit
def run_ticks(stop, Ts, uff, ref, law, cxs, cys, plant, noise, conv, sup, rec, io, fio, flags, hyst):
    """Run ticks ``io[0] .. stop - 1``; returns ``GO`` | ``CANCELLED`` | ``SUPERVISED`` | ``NOT_FINITE``.

    Parameters
    ----------
    uff, ref : (N, 2) the table and the reference.
    law : ``(feedback, closed_x, closed_y)`` as 0/1.
    cxs, cys : each axis controller's ``(indptr, indices, data, x, y, cs, ki_ts, antiwindup)``.
    plant : the plant's ``(indptr, indices, data, xu, out)``; ``noise`` (T, 2) its sensor noise.
    conv : ``[dac_lsb, adc_lsb, adc_range, amp_gain, limit_v]``.
    sup : ``(on, par, st, band2, peak)`` of the supervisor.
    rec : ``(t, w_ref, w, u_ff, u_fb, u)`` the recording.
    io : ``[n, clamps, rule]``; fio : ``[sat_x, sat_y, w_x, w_y, u_x, u_y, a, b, b_x, b_y]``: the
        saturation signs, the plant's output, the last command sent; ``(a, b)`` the refused command
        at NOT_FINITE, the readings at SUPERVISED (with the feedback commands ``b_x, b_y``).
    flags : ``flags[0] != 0``: cancel before the next tick.
    hyst : ``(on, hs_x, z_x, r_x, p_x, hs_y, z_y, r_y, p_y)``: the tube's play operators
        (:func:`plant_sim.chain.play_step`) on each axis's tube voltage.
    """
    fb, fbx, fby = law
    ipx, ixx, dx, xx, yx, csx, kix, awx = cxs
    ipy, ixy, dy, xy, yy, csy, kiy, awy = cys
    pip, pix, pd, xu, pout = plant
    dac_lsb, adc_lsb, rng, gain, lim = conv[0], conv[1], conv[2], conv[3], conv[4]
    sup_on, par, st, band2, peak = sup
    r_t, r_ref, r_w, r_ff, r_fb, r_u = rec
    T = noise.shape[0]
    n = io[0]
    clamps = io[1]
    sat_x, sat_y, pwx, pwy = fio[0], fio[1], fio[2], fio[3]
    status = GO
    while n < stop:
        # read
        wx, wy = pwx, pwy
        if n < T:
            wx, wy = wx + noise[n, 0], wy + noise[n, 1]
        if adc_lsb:
            wx, wy = adc_step(wx, adc_lsb, rng), adc_step(wy, adc_lsb, rng)
        # update
        rx, ry = ref[n, 0], ref[n, 1]
        fx, fy = uff[n, 0], uff[n, 1]
        bx = by = 0.0
        if fb:
            if fbx:
                bx = law_update(ipx, ixx, dx, xx, yx, csx, kix, awx, rx - wx, sat_x)
            if fby:
                by = law_update(ipy, ixy, dy, xy, yy, csy, kiy, awy, ry - wy, sat_y)
        ux, uy = fx + bx, fy + by
        # write: the driver's check and clamp, then the plant chain
        if not (math.isfinite(ux) and math.isfinite(uy)):
            fio[6], fio[7] = ux, uy
            status = NOT_FINITE
            break
        sx, sy = ux, uy
        if sx > lim or sx < -lim:
            sx = lim if sx > 0 else -lim
            clamps += 1
        if sy > lim or sy < -lim:
            sy = lim if sy > 0 else -lim
            clamps += 1
        px, py = sx, sy
        if dac_lsb:
            px, py = np.rint(px / dac_lsb) * dac_lsb, np.rint(py / dac_lsb) * dac_lsb
        px, py = px * gain, py * gain
        if hyst[0]:
            px = play_step(hyst[1], hyst[2], hyst[3], hyst[4], px)
            py = play_step(hyst[5], hyst[6], hyst[7], hyst[8], py)
        pwx, pwy = plant_step(pip, pix, pd, xu, pout, px, py)
        fio[4], fio[5] = sx, sy
        sat_x = 0.0 if sx == ux else (1.0 if ux > sx else -1.0)
        sat_y = 0.0 if sy == uy else (1.0 if uy > sy else -1.0)
        # record
        r_t[n] = n * Ts
        r_ref[n, 0], r_ref[n, 1] = rx, ry
        r_w[n, 0], r_w[n, 1] = wx, wy
        r_ff[n, 0], r_ff[n, 1] = fx, fy
        r_fb[n, 0], r_fb[n, 1] = bx, by
        r_u[n, 0], r_u[n, 1] = sx, sy
        n += 1
        if sup_on:
            rule = check(par, st, band2, peak, n - 1, wx, wy, bx, by, sx != ux, sy != uy)
            if rule:
                io[2] = rule
                fio[6], fio[7], fio[8], fio[9] = wx, wy, bx, by  # what the message names
                status = SUPERVISED
                break
        if flags[0]:
            status = CANCELLED
            break
    io[0], io[1] = n, clamps
    fio[0], fio[1], fio[2], fio[3] = sat_x, sat_y, pwx, pwy
    return status


def _no_law() -> tuple:
    """The arguments of an axis without a controller (never called: its flag is 0)."""
    i = np.zeros(1, np.int64)
    return i, np.zeros(0, np.int64), np.zeros(0), np.zeros(1), np.zeros(1), np.zeros(2), 0.0, False


def _law(c) -> tuple:
    return (*c.csr, c.x, c._y, c.cs, float(c.ki_ts), bool(c.antiwindup))


def eligible(loop) -> bool:
    """Whether :func:`run_ticks` can run ``loop``'s ticks: lockstep, against the in-process plant as
    shipped (no subclass, nothing patched on the instance), with the controllers
    and the supervisor of the product. Anything else runs the Python tick (the same compiled law)."""
    from drivers.base import Driver
    from drivers.sim import SimDriver
    from plant_sim.chain import ModalPlant, PlantChain, Play
    from scanctl.feedback.laws import AxisController
    from scanctl.runtime.supervisor import Supervisor

    drv = loop.driver
    if type(drv) is not SimDriver or drv.realtime != (loop.settings.clock == "realtime"):
        return False
    if set(vars(drv)) & {"read", "write", "_write", "clock"} or type(drv).write is not Driver.write:
        return False
    chain = drv.chain
    if type(chain) is not PlantChain or set(vars(chain)) & {"apply", "advance", "measure", "sample"}:
        return False
    if type(chain.plant) is not ModalPlant:
        return False
    if chain.hyst is not None and any(type(h) is not Play for h in chain.hyst):
        return False
    if loop.feedback and not (type(loop.cx) is AxisController and type(loop.cy) is AxisController):
        return False
    return loop.supervisor is None or type(loop.supervisor) is Supervisor


class Compiled:
    """:func:`run_ticks`'s arguments for one armed loop, and the driver's state synced back."""

    def __init__(self, loop, flags: np.ndarray):
        drv = loop.driver
        chain = drv.chain
        p = chain.plant
        self.loop, self.drv, self.chain = loop, drv, chain
        self.law, self.cxs, self.cys, self.sup, self.rec = loop_args(loop)
        self.plant = (*p.csr, p._buf[0], p._buf[1])
        h = chain.hyst
        self.hyst = ((True, h[0].hs, h[0].z, h[0].r, h[0].p, h[1].hs, h[1].z, h[1].r, h[1].p) if h is not None
                     else (False, np.zeros(7), *(np.zeros(0),) * 3, np.zeros(7), *(np.zeros(0),) * 3))
        self.conv = np.array([chain._dac_lsb, chain._adc_lsb, chain._range, chain._gain, drv.limit_v], float)
        r = loop.rec
        self.io = np.zeros(3, np.int64)
        self.fio = np.zeros(10)
        self.flags = flags
        self.realtime = drv.realtime
        if self.realtime:  # the tube as exact_zoh moves it, on the plant's own state vector
            e = chain._exact
            self.tube = (p.s, e.omega, e.zeta, e.b, e.n_held, e.tau, e.frac, e.c, e.d)
            self.rec = (*self.rec, r.lateness)
            ls = loop.settings
            self.clock = np.zeros(14)
            self.clock[5:11] = (ls.spin_s, 0.0, 0.0, float(ls.overrun_policy == "fault"), ls.max_overruns,
                                ls.max_consecutive_overruns)

    def start(self) -> None:
        """Take the driver's state (tick 0: the plant at rest after open)."""
        p = self.chain.plant
        self.io[:] = (0, self.drv.clamps, 0)
        self.fio[:] = (0.0, 0.0, p.wx, p.wy, *self.drv.last_command, 0.0, 0.0, 0.0, 0.0)
        if self.realtime:  # t0 = 0: :func:`run_ticks_rt` starts the clock at its first tick
            c = self.chain
            self.clock[:5] = (0.0, c._t, *c._held, c._t)
            self.clock[6:8] = 0.0
            self.clock[12:14] = c._exact.output(c.plant.s)

    def warm(self) -> None:
        """Load (or, once per machine, compile) the machine code before the clock starts: a call that
        runs no tick."""
        self.start()
        self.run(0)
        self.sync()  # in real time it calls the tube's compiled output: its first call loads it (~3 ms)

    def run(self, stop: int) -> int:
        lp = self.loop
        if self.realtime:
            return run_ticks_rt(stop, lp.Ts, lp.u_ff, lp.w_ref, self.law, self.cxs, self.cys, self.tube,
                                self.chain.noise, self.conv, self.sup, self.rec, self.io, self.fio,
                                self.flags, self.clock, self.hyst)
        return run_ticks(stop, lp.Ts, lp.u_ff, lp.w_ref, self.law, self.cxs, self.cys, self.plant,
                         self.chain.noise, self.conv, self.sup, self.rec, self.io, self.fio, self.flags,
                         self.hyst)

    def sync(self) -> int:
        """Give the driver and the plant chain the state the ticks left; returns the tick reached."""
        n = int(self.io[0])
        f = self.fio.tolist()
        self.drv.clamps = int(self.io[1])
        self.drv.last_command = (f[4], f[5])
        self.chain.tick = n
        self.chain.plant.wx, self.chain.plant.wy = f[2], f[3]
        if self.realtime:
            c = self.clock.tolist()
            self.chain._t, self.chain._held = c[1], (c[2], c[3])
            self.chain.plant.wx, self.chain.plant.wy = self.chain._exact.output(self.chain.plant.s)
            self.drv.sample_time_s = c[4]
        self.loop.rec.n = n
        return n

    @property
    def overruns(self) -> tuple[int, int, float]:
        return pace_overruns(self.clock) if self.realtime else (0, 0, 0.0)


def loop_args(loop) -> tuple:
    """``(law, cxs, cys, sup, rec)``: the control law's, the supervisor's and the recording's
    arguments of the compiled ticks for an armed ``loop`` (every kernel takes them alike)."""
    fb = loop.feedback
    law = (int(fb), int(loop.axes[0]), int(loop.axes[1]))
    cxs = _law(loop.cx) if fb else _no_law()
    cys = _law(loop.cy) if fb else _no_law()
    sup = loop.supervisor
    sa = ((True, sup.par, sup.st, sup.band2, sup.peak) if sup is not None else
          (False, np.zeros(15), np.zeros(14), np.zeros((1, 2)), np.zeros((1, 2))))
    r = loop.rec
    return law, cxs, cys, sa, (r.t, r.w_ref, r.w, r.u_ff, r.u_fb, r.u)


def pace_overruns(clock: np.ndarray) -> tuple[int, int, float]:
    """(late ticks, late in a row, the last lateness past the policy) of a real-time kernel's
    ``clock`` (its ``pace`` in ``clock[6:12]``)."""
    return int(clock[6]), int(clock[7]), float(clock[11])


def warm_parts(loop) -> None:
    """Load the compiled parts the Python tick calls (law, supervisor check, plant step, play
    operators, the wall-clock tube) on scratch copies of their state, so the first tick of a
    Python-driven loop pays no load either."""
    for c in (loop.cx, loop.cy) if loop.feedback else ():
        law_update(*c.csr, c.x.copy(), c._y.copy(), c.cs.copy(), float(c.ki_ts), bool(c.antiwindup), 0.0, 0.0)
    sup = loop.supervisor
    if sup is not None:
        check(sup.par, sup.st.copy(), sup.band2, sup.peak, 0, 0.0, 0.0, 0.0, 0.0, False, False)
        late(sup.par, sup.st.copy(), 0)
    chain = getattr(loop.driver, "chain", None)
    p = getattr(chain, "plant", None)
    if p is not None and hasattr(p, "csr"):
        plant_step(*p.csr, p._buf[0].copy(), p._buf[1].copy(), 0.0, 0.0)
    for h in getattr(chain, "hyst", None) or ():
        if hasattr(h, "hs"):
            play_step(h.hs.copy(), h.z.copy(), h.r, h.p, 0.0)
    ex = getattr(chain, "_exact", None)  # the in-process tube on the wall clock
    if ex is not None:
        s = p.s.copy()
        ex.advance(s, 0.0, 0.0, 0.0)
        ex.output(s)


# ----- real time: the same tick paced by the wall clock, the tube between real arrival times -------

_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
_nanosleep = types.ExternalFunction("nanosleep", types.int32(types.voidptr, types.voidptr))
CLOCK_MONOTONIC = 1  # what time.perf_counter reads on Linux


@njit
def _now(ts: np.ndarray) -> float:
    """``time.perf_counter()`` from compiled code: CLOCK_MONOTONIC, s (``ts``: an int64 scratch of 4)."""
    _clock_gettime(CLOCK_MONOTONIC, ts.ctypes)
    return ts[0] + ts[1] * 1e-9


@njit
def _sleep(ts: np.ndarray, s: float) -> None:
    ts[2] = int(s)
    ts[3] = int((s - ts[2]) * 1e9)
    _nanosleep(ts[2:].ctypes, ts[2:].ctypes)


@njit
def _until(ts, deadline, spin):
    """Sleep, then spin (the last ``spin`` s), to the time ``deadline``."""
    now = _now(ts)
    if deadline - now > spin:
        _sleep(ts, deadline - now - spin)
    while _now(ts) < deadline:
        pass


@njit
def _count(late, n, Ts, pace, late_rec):
    """Tick ``n`` started ``late`` s after its deadline: recorded, and the overrun policy's count;
    returns 0 on time, 1 late (counted), 2 late past the policy (``pace`` as :func:`run_ticks_rt`)."""
    late_rec[n] = late
    if late > Ts:
        pace[0] += 1.0
        pace[1] += 1.0
        if pace[2] and (pace[0] > pace[3] or pace[1] > pace[4]):
            pace[5] = late
            return 2
        return 1
    pace[1] = 0.0
    return 0


@njit
def _wait(ts, t0, n, Ts, spin, pace, late_rec):
    """Wait for tick ``n``'s deadline (:func:`_until`), then :func:`_count` its lateness."""
    deadline = t0 + n * Ts
    _until(ts, deadline, spin)
    return _count(_now(ts) - deadline, n, Ts, pace, late_rec)


@njit
def run_ticks_rt(stop, Ts, uff, ref, law, cxs, cys, tube, noise, conv, sup, rec, io, fio, flags, clock, hyst):
    """:func:`run_ticks` in real time: each tick waits for its deadline ``t0 + n Ts``, the tube
    moves over the real intervals between reads and command arrivals (:func:`plant_sim.exact_zoh.advance`,
    the tube voltage held in ``clock[2:4]``), and the overrun policy holds.

    The converter samples on the loop's clock, as a DAQ card's hardware-timed single-point input
    does: tick ``n`` reads the tube as it was at its deadline ``t0 + n Ts`` (the edge's sample,
    held by the converter when the previous tick wrote later than that), wherever in the period
    the code gets to the read; the command acts from when the code writes it. A late tick then
    delays its command, never shifts its sample against its reference, and costs what that costs.

    ``tube = (s, omega, zeta, b, n_held, tau, frac, c, d)``; ``clock = [t0, t_tube, held_x, held_y,
    t_sample, spin, pace (6), sample_x, sample_y]``; ``pace = clock[6:12] = [overruns, in_a_row,
    fault?, max_total, max_run, late]`` (status ``OVERRUN`` past the policy); ``rec`` has the
    lateness last; ``t0 = 0``: the clock starts at the first tick.
    """
    fb, fbx, fby = law
    ipx, ixx, dx, xx, yx, csx, kix, awx = cxs
    ipy, ixy, dy, xy, yy, csy, kiy, awy = cys
    s, om, ze, bb, nh, tau, frac, cc, dd = tube
    dac_lsb, adc_lsb, rng, gain, lim = conv[0], conv[1], conv[2], conv[3], conv[4]
    sup_on, par, st, band2, peak = sup
    r_t, r_ref, r_w, r_ff, r_fb, r_u, r_late = rec
    ts = np.zeros(4, np.int64)
    pace = clock[6:12]
    T = noise.shape[0]
    n = io[0]
    clamps = io[1]
    sat_x, sat_y = fio[0], fio[1]
    status = GO
    if clock[0] == 0.0:  # the clock starts here, in compiled code: tick 0 is due now
        clock[0] = _now(ts)
    while n < stop:
        lag = _wait(ts, clock[0], n, Ts, clock[5], pace, r_late)
        if lag == 2:
            status = OVERRUN
            break
        if lag == 1 and sup_on:  # a late tick: the supervisor's envelope rules hold their verdict a while
            late(par, st, n)
        # read: the sample the converter latched at this tick's edge of the sample clock (its
        # deadline), not the tube at the moment the code gets here
        tb = clock[0] + n * Ts
        if tb > clock[1]:
            advance(s, tb - clock[1], clock[2], clock[3], om, ze, bb, nh, tau, frac)
            clock[1] = clock[4] = tb
            clock[12], clock[13] = output(s, cc, dd, nh)
        wx, wy = clock[12], clock[13]
        if n < T:
            wx, wy = wx + noise[n, 0], wy + noise[n, 1]
        if adc_lsb:
            wx, wy = adc_step(wx, adc_lsb, rng), adc_step(wy, adc_lsb, rng)
        # update
        rx, ry = ref[n, 0], ref[n, 1]
        fx, fy = uff[n, 0], uff[n, 1]
        bx = by = 0.0
        if fb:
            if fbx:
                bx = law_update(ipx, ixx, dx, xx, yx, csx, kix, awx, rx - wx, sat_x)
            if fby:
                by = law_update(ipy, ixy, dy, xy, yy, csy, kiy, awy, ry - wy, sat_y)
        ux, uy = fx + bx, fy + by
        if not (math.isfinite(ux) and math.isfinite(uy)):
            fio[6], fio[7] = ux, uy
            status = NOT_FINITE
            break
        sx, sy = ux, uy
        if sx > lim or sx < -lim:
            sx = lim if sx > 0 else -lim
            clamps += 1
        if sy > lim or sy < -lim:
            sy = lim if sy > 0 else -lim
            clamps += 1
        # write: the command arrives now; the tube moves to now with the old one (the converter
        # latching the next tick's sample on the way, when this tick is that late), then holds the new one
        t = _now(ts)
        tb = clock[0] + (n + 1) * Ts
        if t > tb and tb > clock[1]:
            advance(s, tb - clock[1], clock[2], clock[3], om, ze, bb, nh, tau, frac)
            clock[1] = clock[4] = tb
            clock[12], clock[13] = output(s, cc, dd, nh)
        advance(s, t - clock[1], clock[2], clock[3], om, ze, bb, nh, tau, frac)
        clock[1] = t
        px, py = sx, sy
        if dac_lsb:
            px, py = np.rint(px / dac_lsb) * dac_lsb, np.rint(py / dac_lsb) * dac_lsb
        px, py = px * gain, py * gain
        if hyst[0]:  # rate-independent: the play operators act once, when the command arrives
            px = play_step(hyst[1], hyst[2], hyst[3], hyst[4], px)
            py = play_step(hyst[5], hyst[6], hyst[7], hyst[8], py)
        clock[2], clock[3] = px, py
        fio[4], fio[5] = sx, sy
        sat_x = 0.0 if sx == ux else (1.0 if ux > sx else -1.0)
        sat_y = 0.0 if sy == uy else (1.0 if uy > sy else -1.0)
        r_t[n] = n * Ts
        r_ref[n, 0], r_ref[n, 1] = rx, ry
        r_w[n, 0], r_w[n, 1] = wx, wy
        r_ff[n, 0], r_ff[n, 1] = fx, fy
        r_fb[n, 0], r_fb[n, 1] = bx, by
        r_u[n, 0], r_u[n, 1] = sx, sy
        n += 1
        io[0] = n  # published every tick: the run's own thread watches it for progress
        if sup_on:
            rule = check(par, st, band2, peak, n - 1, wx, wy, bx, by, sx != ux, sy != uy)
            if rule:
                io[2] = rule
                fio[6], fio[7], fio[8], fio[9] = wx, wy, bx, by
                status = SUPERVISED
                break
        if flags[0]:
            status = CANCELLED
            break
    io[0], io[1] = n, clamps
    fio[0], fio[1] = sat_x, sat_y
    return status
