"""The compiled lockstep tick through the plant process over the shared-memory link.

:func:`run_ticks_shm` is :func:`scanctl.runtime.kernel.run_ticks` with the plant in another
process: **read** (the measurement the last exchange brought) → **update** (reference and table,
:func:`scanctl.feedback.laws.law_update`) → **write** (the driver's finite check and clamp, as
:meth:`drivers.base.Driver.write`; the command into the command mailbox, and a spin on the
measurement mailbox for the plant's answer, the next tick's reading) → **record** → the
supervisor's :func:`scanctl.runtime.supervisor.check` → the cancel flag. The words of the segment
(:mod:`plant_sim.sil.shm`) are read and written with the atomic acquire loads and release stores
of :mod:`plant_sim.atomics`, so the spin re-reads memory every pass and the seqlock's order holds.

The compiled code keeps only the fast path. It returns to Python (:class:`Compiled` handles
these and calls it again) when the answer did not come within :data:`SPIN` passes, or came as
anything but the measurement of the expected tick (an error reply, another tick: ``WAIT`` —
:meth:`drivers.shm_link.ShmLink.read_lockstep` then waits, blocks on the doorbell, raises the
plant's refusal as :class:`drivers.base.DriverFault` and a silent plant as
:class:`drivers.base.DriverTimeout`), and when the plant sleeps on its doorbell (``RING``). A
lost plant (its liveliness gone) is checked at every return, as the Python read checks it at
every tick, and a dead one stops answering, which ends a spin.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.base import DriverFault
from plant_sim.atomics import load_acquire, relax, store_release
from plant_sim.jit import njit
from plant_sim.sil.shm import C, M
from plant_sim.sil.shm_fast import compiled_enabled
from scanctl.feedback.laws import law_update
from scanctl.runtime.kernel import CANCELLED, GO, NOT_FINITE, SUPERVISED, _law, _no_law
from scanctl.runtime.supervisor import check

__all__ = ["SPIN", "WAIT", "RING", "run_ticks_shm", "eligible", "Compiled"]

SPIN = 1 << 16  # passes spun for an answer before Python waits: ≈ 0.5-1 ms with the yields of
# plant_sim.atomics.relax past the first 2048 (a round trip is ≈ 1-5 µs when both ends have a core)
WAIT, RING = 10, 11  # back to Python: wait for the answer there; ring the plant's doorbell
# the layout's word indices as plain ints (compiled code takes module-level constants)
C_SEQ, C_EPOCH, C_TICK, C_UX, C_UY, C_WAITS = C.SEQ, C.EPOCH, C.TICK, C.UX, C.UY, C.WAITS
M_SEQ, M_EPOCH, M_TICK, M_WX, M_WY, M_CODE = M.SEQ, M.EPOCH, M.TICK, M.WX, M.WY, M.CODE


@njit
def _command(a, f, s, epoch, tick, ux, uy):
    """The command mailbox, seqlock (odd while writing) → its new seq; as :meth:`ShmLink.write`."""
    store_release(a, C_SEQ, s + 1)
    store_release(a, C_EPOCH, epoch)
    store_release(a, C_TICK, tick)
    store_release(f, C_UX, ux)
    store_release(f, C_UY, uy)
    store_release(a, C_SEQ, s + 2)
    return s + 2


@njit
def _answer(a, f, last, tick, epoch, spin, w):
    """Spin until the measurement mailbox changes from seq ``last``; its new seq if it holds the
    measurement of ``tick`` (put in ``w``), else ``-1`` (no answer within ``spin`` passes, or one
    Python must judge: an error reply, another tick or epoch; nothing is taken then)."""
    k = 0
    while k < spin:
        s1 = load_acquire(a, M_SEQ)
        if s1 != last and not s1 & 1:
            ep, t, code = load_acquire(a, M_EPOCH), load_acquire(a, M_TICK), load_acquire(a, M_CODE)
            wx, wy = load_acquire(f, M_WX), load_acquire(f, M_WY)
            if load_acquire(a, M_SEQ) != s1:
                continue  # overwritten while read: read again
            if code != 0 or t != tick or ep != epoch:
                return -1
            w[0], w[1] = wx, wy
            return s1
        k += 1
        relax(k)
    return -1


@njit
def _update(law, cxs, cys, rx, ry, wx, wy, sat_x, sat_y):
    """The feedback commands of the closed axes (:func:`law_update`), as :func:`run_ticks`."""
    fb, fbx, fby = law
    bx = by = 0.0
    if fb:
        if fbx:
            ipx, ixx, dx, xx, yx, csx, kix, awx = cxs
            bx = law_update(ipx, ixx, dx, xx, yx, csx, kix, awx, rx - wx, sat_x)
        if fby:
            ipy, ixy, dy, xy, yy, csy, kiy, awy = cys
            by = law_update(ipy, ixy, dy, xy, yy, csy, kiy, awy, ry - wy, sat_y)
    return bx, by


@njit
def _clamp(u, lim):
    """:meth:`drivers.base.Driver.write`'s clamp of one channel → ``(sent, 1 if clamped else 0)``."""
    if u > lim or u < -lim:
        return (lim if u > 0 else -lim), 1
    return u, 0


@njit
def _record(rec, n, Ts, rx, ry, wx, wy, fx, fy, bx, by, sx, sy):
    r_t, r_ref, r_w, r_ff, r_fb, r_u = rec
    r_t[n] = n * Ts
    r_ref[n, 0], r_ref[n, 1] = rx, ry
    r_w[n, 0], r_w[n, 1] = wx, wy
    r_ff[n, 0], r_ff[n, 1] = fx, fy
    r_fb[n, 0], r_fb[n, 1] = bx, by
    r_u[n, 0], r_u[n, 1] = sx, sy


@njit
def run_ticks_shm(stop, Ts, uff, ref, law, cxs, cys, lim, sup, rec, io, fio, flags, a, f, spin):
    """Run ticks ``io[0] .. stop - 1`` through the segment ``(a, f)``; returns ``GO | CANCELLED |
    SUPERVISED | NOT_FINITE`` as :func:`scanctl.runtime.kernel.run_ticks` does, or ``WAIT | RING``.

    ``io = [n, clamps, rule, pending, command seq, measurement seq, epoch, answers]``: ``pending``
    1 while the answer to the command of tick ``n - 1`` is still to be taken; ``answers`` counts the
    answers taken here. ``fio`` as :func:`run_ticks` (``w_x, w_y``: the last measurement taken).
    """
    sup_on, par, st, band2, peak = sup
    n, clamps, pending, cseq, mseq, epoch = io[0], io[1], io[3], io[4], io[5], io[6]
    sat_x, sat_y = fio[0], fio[1]
    w = fio[2:4]
    status = GO
    while True:
        if pending:  # the plant's answer to the last command: the measurement of tick n
            got = _answer(a, f, mseq, n, epoch, spin, w)
            if got < 0:
                status = WAIT
                break
            mseq, pending = got, 0
            io[7] += 1
        if n >= stop:
            break
        wx, wy = w[0], w[1]  # read
        rx, ry, fx, fy = ref[n, 0], ref[n, 1], uff[n, 0], uff[n, 1]  # update
        bx, by = _update(law, cxs, cys, rx, ry, wx, wy, sat_x, sat_y)
        ux, uy = fx + bx, fy + by
        if not (math.isfinite(ux) and math.isfinite(uy)):  # write: the driver's check and clamp
            fio[6], fio[7] = ux, uy
            status = NOT_FINITE
            break
        (sx, cx), (sy, cy) = _clamp(ux, lim), _clamp(uy, lim)
        clamps += cx + cy
        cseq = _command(a, f, cseq, epoch, n, sx, sy)  # ... then the command to the plant
        pending = 1
        fio[4], fio[5] = sx, sy
        sat_x = 0.0 if sx == ux else (1.0 if ux > sx else -1.0)
        sat_y = 0.0 if sy == uy else (1.0 if uy > sy else -1.0)
        _record(rec, n, Ts, rx, ry, wx, wy, fx, fy, bx, by, sx, sy)
        n += 1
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
        if load_acquire(a, C_WAITS):  # the plant blocks on its doorbell: Python rings it
            status = RING
            break
    io[0], io[1], io[3], io[4], io[5] = n, clamps, pending, cseq, mseq
    fio[0], fio[1] = sat_x, sat_y
    return status


def eligible(loop) -> bool:
    """Whether :func:`run_ticks_shm` can run ``loop``'s ticks: lockstep, a
    :class:`drivers.zenoh_driver.ZenohDriver` as shipped whose per-tick exchange is on the
    shared-memory link, and the controllers and supervisor of the product (and
    ``SCANCTL_SHM_COMPILED`` is not ``0``: :func:`plant_sim.sil.shm_fast.compiled_enabled`)."""
    from drivers.base import Driver
    from drivers.shm_link import ShmLink
    from drivers.zenoh_driver import ZenohDriver
    from scanctl.feedback.laws import AxisController
    from scanctl.runtime.supervisor import Supervisor

    drv = loop.driver
    if not compiled_enabled() or type(drv) is not ZenohDriver:
        return False
    if loop.settings.clock != "lockstep" or drv.clock != "lockstep":
        return False
    link = drv.shm
    if drv.link != "shm" or type(link) is not ShmLink or type(drv).write is not Driver.write:
        return False
    v = vars(drv)
    if "write" in v or v.get("read") != drv._read_shm_lockstep or v.get("_write") != link.write:
        return False
    if loop.feedback and not (type(loop.cx) is AxisController and type(loop.cy) is AxisController):
        return False
    return loop.supervisor is None or type(loop.supervisor) is Supervisor


class Compiled:
    """:func:`run_ticks_shm`'s arguments for one armed loop, the rare cases in Python, and the
    driver's and link's state synced back (the interface of :class:`scanctl.runtime.kernel.Compiled`).

    ``answers`` counts the plant's answers taken by compiled code, ``waits`` those Python waited
    for (the budget ran out, or the answer was not the expected measurement)."""

    realtime = False
    overruns = (0, 0, 0.0)

    def __init__(self, loop, flags: np.ndarray):
        drv = loop.driver
        self.loop, self.drv, self.link = loop, drv, drv.shm
        fb = loop.feedback
        self.law = (int(fb), int(loop.axes[0]), int(loop.axes[1]))
        self.cxs = _law(loop.cx) if fb else _no_law()
        self.cys = _law(loop.cy) if fb else _no_law()
        sup = loop.supervisor
        self.sup = ((True, sup.par, sup.st, sup.band2, sup.peak) if sup is not None else
                    (False, np.zeros(12), np.zeros(10), np.zeros((1, 2)), np.zeros((1, 2))))
        r = loop.rec
        self.rec = (r.t, r.w_ref, r.w, r.u_ff, r.u_fb, r.u)
        self.a, self.f = self.link.seg.arrays()
        self.io = np.zeros(8, np.int64)
        self.fio = np.zeros(10)
        self.flags = flags
        self.waits = 0
        self.rings = 0

    @property
    def answers(self) -> int:
        return int(self.io[7])

    def start(self) -> None:
        """Take the driver's and the link's state (tick 0: the reset's measurement in hand)."""
        drv, link = self.drv, self.link
        n = 0
        pending = int(drv._have_tick != n)
        self.io[:] = (n, drv.clamps, 0, pending, link._cseq, link._mseq, link.epoch, self.io[7])
        self.fio[:] = (0.0, 0.0, *drv._have, *drv.last_command, 0.0, 0.0, 0.0, 0.0)

    def warm(self) -> None:
        """Load (or, once per machine, compile) the machine code: a call that runs no tick."""
        self.start()
        run_ticks_shm(0, self.loop.Ts, self.loop.u_ff, self.loop.w_ref, self.law, self.cxs, self.cys,
                      float(self.drv.limit_v), self.sup, self.rec, self.io, self.fio, self.flags, self.a,
                      self.f, SPIN)
        self.sync()

    def run(self, stop: int) -> int:
        lp, lim = self.loop, float(self.drv.limit_v)
        while True:
            if self.drv._lost is not None:
                raise DriverFault(self.drv._lost)
            status = run_ticks_shm(stop, lp.Ts, lp.u_ff, lp.w_ref, self.law, self.cxs, self.cys, lim,
                                   self.sup, self.rec, self.io, self.fio, self.flags, self.a, self.f, SPIN)
            if status == RING:
                self.rings += 1
                self.link._ring()
            elif status == WAIT:
                self._wait()
            else:
                return status

    def _wait(self) -> None:
        """The answer to the last command, the Python way: block, time out, raise the plant's refusal."""
        self.sync()
        n = int(self.io[0])
        self.waits += 1
        wx, wy = self.drv.read(n)  # raises DriverFault / DriverTimeout
        self.io[3], self.io[5] = 0, self.link._mseq
        self.fio[2], self.fio[3] = wx, wy

    def sync(self) -> int:
        """Give the driver, the link and the loop the state the ticks left; returns the tick reached."""
        n, pending = int(self.io[0]), int(self.io[3])
        drv, link = self.drv, self.link
        f = self.fio.tolist()
        drv.clamps = int(self.io[1])
        drv.last_command = (f[4], f[5])
        link._cseq, link._mseq = int(self.io[4]), int(self.io[5])
        drv._have_tick, drv._have = n - pending, (f[2], f[3])
        self.loop.rec.n = n
        return n
