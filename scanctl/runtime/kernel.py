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
"""

from __future__ import annotations

import math

import numpy as np

from plant_sim.chain import plant_step
from plant_sim.jit import njit
from scanctl.feedback.laws import law_update
from scanctl.runtime.supervisor import check

__all__ = ["CHUNK", "GO", "CANCELLED", "SUPERVISED", "NOT_FINITE", "run_ticks"]

# ticks per call: returning to Python costs ~1 µs, a 4096-tick chunk ~1 ms of compiled work
CHUNK = 4096
GO, CANCELLED, SUPERVISED, NOT_FINITE = 0, 1, 2, 3


@njit
def _adc(w: float, lsb: float, r: float) -> float:
    """The ADC of :meth:`plant_sim.chain.PlantChain.sample` (``round`` is ``rint``: half to even)."""
    q = np.rint(w / lsb) * lsb
    q = q if not (-r > q) else -r  # Python's max(q, -r)
    return q if not (r < q) else r  # min(., r)


@njit
def run_ticks(stop, Ts, uff, ref, law, cxs, cys, plant, noise, conv, sup, rec, io, fio, flags):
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
            wx, wy = _adc(wx, adc_lsb, rng), _adc(wy, adc_lsb, rng)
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
        pwx, pwy = plant_step(pip, pix, pd, xu, pout, px * gain, py * gain)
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
    shipped (no subclass, nothing patched on the instance) with a linear tube, with the controllers
    and the supervisor of the product. Anything else runs the Python tick (the same compiled law)."""
    from drivers.base import Driver
    from drivers.sim import SimDriver
    from plant_sim.chain import ModalPlant, PlantChain
    from scanctl.feedback.laws import AxisController
    from scanctl.runtime.supervisor import Supervisor

    drv = loop.driver
    if loop.settings.clock != "lockstep" or type(drv) is not SimDriver:
        return False
    if set(vars(drv)) & {"read", "write", "_write"} or type(drv).write is not Driver.write:
        return False
    chain = drv.chain
    if type(chain) is not PlantChain or set(vars(chain)) & {"apply", "advance", "measure", "sample"}:
        return False
    if chain.hyst is not None or type(chain.plant) is not ModalPlant:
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
        fb = loop.feedback
        self.loop, self.drv, self.chain = loop, drv, chain
        self.law = (int(fb), int(loop.axes[0]), int(loop.axes[1]))
        self.cxs = _law(loop.cx) if fb else _no_law()
        self.cys = _law(loop.cy) if fb else _no_law()
        self.plant = (*p.csr, p._buf[0], p._buf[1])
        self.conv = np.array([chain._dac_lsb, chain._adc_lsb, chain._range, chain._gain, drv.limit_v], float)
        sup = loop.supervisor
        self.sup = ((True, sup.par, sup.st, sup.band2, sup.peak) if sup is not None else
                    (False, np.zeros(12), np.zeros(10), np.zeros((1, 2)), np.zeros((1, 2))))
        r = loop.rec
        self.rec = (r.t, r.w_ref, r.w, r.u_ff, r.u_fb, r.u)
        self.io = np.zeros(3, np.int64)
        self.fio = np.zeros(10)
        self.flags = flags

    def start(self) -> None:
        """Take the driver's state (tick 0: the plant at rest after open)."""
        p = self.chain.plant
        self.io[:] = (0, self.drv.clamps, 0)
        self.fio[:] = (0.0, 0.0, p.wx, p.wy, *self.drv.last_command, 0.0, 0.0, 0.0, 0.0)

    def warm(self) -> None:
        """Load (or, once per machine, compile) the machine code before the clock starts: a call that
        runs no tick."""
        self.start()
        self.run(0)

    def run(self, stop: int) -> int:
        lp = self.loop
        return run_ticks(stop, lp.Ts, lp.u_ff, lp.w_ref, self.law, self.cxs, self.cys, self.plant,
                         self.chain.noise, self.conv, self.sup, self.rec, self.io, self.fio, self.flags)

    def sync(self) -> int:
        """Give the driver and the plant chain the state the ticks left; returns the tick reached."""
        n = int(self.io[0])
        f = self.fio.tolist()
        self.drv.clamps = int(self.io[1])
        self.drv.last_command = (f[4], f[5])
        self.chain.tick = n
        self.chain.plant.wx, self.chain.plant.wy = f[2], f[3]
        self.loop.rec.n = n
        return n


def warm_parts(loop) -> None:
    """Load the compiled parts the Python tick calls (law, supervisor check, plant step) on scratch
    copies of their state, so the first tick of a Python-driven loop pays no load either."""
    for c in (loop.cx, loop.cy) if loop.feedback else ():
        law_update(*c.csr, c.x.copy(), c._y.copy(), c.cs.copy(), float(c.ki_ts), bool(c.antiwindup), 0.0, 0.0)
    sup = loop.supervisor
    if sup is not None:
        check(sup.par, sup.st.copy(), sup.band2, sup.peak, 0, 0.0, 0.0, 0.0, 0.0, False, False)
    p = getattr(getattr(loop.driver, "chain", None), "plant", None)
    if p is not None and hasattr(p, "csr"):
        plant_step(*p.csr, p._buf[0].copy(), p._buf[1].copy(), 0.0, 0.0)
