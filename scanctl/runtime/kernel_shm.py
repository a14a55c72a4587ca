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
import time

import numpy as np

from drivers.base import DriverFault
from plant_sim.atomics import load_acquire, relax, store_release
from plant_sim.jit import njit
from plant_sim.sil.shm import C, H, M
from plant_sim.sil.shm_fast import compiled_enabled, ring_sample
from plant_sim.sil.wire import Status, status_name
from scanctl.feedback.laws import law_update
from scanctl.runtime.kernel import (
    CANCELLED,
    GO,
    NOT_FINITE,
    OVERRUN,
    STALE,
    SUPERVISED,
    _count,
    _now,
    _until,
    loop_args,
    pace_overruns,
)
from scanctl.runtime.supervisor import check, late

__all__ = ["SPIN", "WAIT", "RING", "REFUSED", "WATCHDOG", "run_ticks_shm", "run_ticks_shm_rt", "eligible",
           "Compiled"]

SPIN = 1 << 16  # passes spun for an answer before Python waits: ≈ 0.5-1 ms with the yields of
# plant_sim.atomics.relax past the first 2048 (a round trip is ≈ 1-5 µs when both ends have a core)
WAIT, RING = 10, 11  # back to Python: wait for the answer there; ring the plant's doorbell
REFUSED, WATCHDOG = 12, 13  # real time: the plant refused a command (error reply); its watchdog tripped
# the layout's word indices as plain ints (compiled code takes module-level constants)
C_SEQ, C_EPOCH, C_TICK, C_UX, C_UY, C_WAITS = C.SEQ, C.EPOCH, C.TICK, C.UX, C.UY, C.WAITS
M_SEQ, M_EPOCH, M_TICK, M_WX, M_WY, M_CODE = M.SEQ, M.EPOCH, M.TICK, M.WX, M.WY, M.CODE
M_T_SAMPLE, H_WATCHDOG = M.T_SAMPLE, H.WATCHDOG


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
def _sat(s, u):
    """The anti-windup's saturation sign of a channel: 0 when sent as asked, else the side clamped."""
    return 0.0 if s == u else (1.0 if u > s else -1.0)


@njit
def _supervised(sup, io, fio, n, wx, wy, bx, by, clamped_x, clamped_y):
    """The supervisor's check of tick ``n - 1`` (:func:`scanctl.runtime.supervisor.check`); true when
    it stops the loop: its rule in ``io[2]``, the tick's readings and feedback in ``fio[6:10]``."""
    sup_on, par, st, band2, peak = sup
    if not sup_on:
        return False
    rule = check(par, st, band2, peak, n - 1, wx, wy, bx, by, clamped_x, clamped_y)
    if rule:
        io[2] = rule
        fio[6], fio[7], fio[8], fio[9] = wx, wy, bx, by
        return True
    return False


@njit
def run_ticks_shm(stop, Ts, uff, ref, law, cxs, cys, lim, sup, rec, io, fio, flags, a, f, spin):
    """Run ticks ``io[0] .. stop - 1`` through the segment ``(a, f)``; returns ``GO | CANCELLED |
    SUPERVISED | NOT_FINITE`` as :func:`scanctl.runtime.kernel.run_ticks` does, or ``WAIT | RING``.

    ``io = [n, clamps, rule, pending, command seq, measurement seq, epoch, answers]``: ``pending``
    1 while the answer to the command of tick ``n - 1`` is still to be taken; ``answers`` counts the
    answers taken here. ``fio`` as :func:`run_ticks` (``w_x, w_y``: the last measurement taken).
    """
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
        sat_x, sat_y = _sat(sx, ux), _sat(sy, uy)
        _record(rec, n, Ts, rx, ry, wx, wy, fx, fy, bx, by, sx, sy)
        n += 1
        if _supervised(sup, io, fio, n, wx, wy, bx, by, sx != ux, sy != uy):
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


# ----- real time: the plant's sample clock through the segment ----------------------------------


@njit
def _sample(a, f, mseq, want, give_up, ts, have, wd0, epoch, rs):
    """Spin until the measurement mailbox holds the sample of the plant's tick ``want`` or a newer
    one, or until the time ``give_up``; returns ``(seq taken, GO | REFUSED | WATCHDOG)`` (an error
    reply, its code in ``have[4]``; the plant's watchdog count moved from ``wd0``).

    ``have = [w_x, w_y, tick, t_sample, code, u_x, u_y, u_tick, u_t_sample]``: the newest sample
    the mailbox held (its age says whether the plant is alive and on time), and the one the tick
    is to use: ``want``'s own from the sample ring when the mailbox is past it (the plant published
    several at once, or the loop is behind), else the newest (``want``'s, or at ``give_up`` the
    newest there is: its age decides); ``rs`` scratch (3)."""
    while True:
        s1 = load_acquire(a, M_SEQ)
        if s1 != mseq and not s1 & 1:
            t, code = load_acquire(a, M_TICK), load_acquire(a, M_CODE)
            wx, wy, tsm = load_acquire(f, M_WX), load_acquire(f, M_WY), load_acquire(f, M_T_SAMPLE)
            if load_acquire(a, M_SEQ) == s1:
                mseq = s1
                if code != 0:
                    have[4] = code
                    return mseq, REFUSED
                have[0], have[1], have[2], have[3] = wx, wy, t, tsm
        if have[2] >= want:
            if have[2] > want and ring_sample(a, f, epoch, want, rs):
                have[5], have[6], have[7], have[8] = rs[0], rs[1], want, rs[2]
            else:
                have[5], have[6], have[7], have[8] = have[0], have[1], have[2], have[3]
            return mseq, GO
        if load_acquire(a, H_WATCHDOG) != wd0:
            return mseq, WATCHDOG
        if _now(ts) > give_up:
            have[5], have[6], have[7], have[8] = have[0], have[1], have[2], have[3]
            return mseq, GO


@njit
def run_ticks_shm_rt(stop, Ts, uff, ref, law, cxs, cys, lim, sup, rec, r_late, io, fio, flags, a, f, clock,
                     have):
    """:func:`run_ticks_shm` in real time: each tick waits for its deadline, reads the sample the
    plant process took at its own clock's edge just before it, and writes its command, which the
    plant latches when it sees it (its honest time line).

    The deadlines sit ``lag`` after the plant's sample edges ``e0 + k Ts`` (the plant's ``t0``):
    tick 0's is the first ``e0 + k0 Ts + lag`` from the call on (computed here: no Python runs
    between it and the first tick), and tick ``n`` uses the sample of the plant's tick ``k0 + n``,
    spinning for it if it is not there yet, until it is ``max_age`` old; the newest sample the
    plant published is then checked for its age (``STALE``), as
    :meth:`scanctl.runtime.loop._Pacer.check_age` does. A dead or frozen plant therefore stops the
    run within ``max_age``. The tick closes on its own edge's sample, from the segment's sample
    ring when the plant has published past it (after a stall it publishes every boundary it
    reached at once; a late loop catches up on them), as the in-process converter samples on its
    clock: a late tick delays its command, and never closes twice on one sample (which winds the
    integrators up on where the tube was). A tick's lateness is counted when
    it has both its deadline and its sample: a plant late to publish makes the tick late (its
    command goes out late), for the overrun policy and the supervisor's hold as any late tick.

    ``clock = [t0, e0, lag, max_age, -, spin, pace (6)]`` (``t0 = 0``: set here; ``pace`` as
    :func:`scanctl.runtime.kernel.run_ticks_rt`); ``io = [n, clamps, rule, k0, command seq,
    measurement seq, epoch, the plant's watchdog count]``; ``fio`` as :func:`run_ticks_shm`
    (``fio[6]``: the stale sample's age); ``r_late`` each tick's lateness.
    """
    sup_on, par, st = sup[0], sup[1], sup[2]
    ts = np.zeros(4, np.int64)
    rs = np.zeros(3)
    pace = clock[6:12]
    n, clamps, cseq, mseq, epoch, wd0 = io[0], io[1], io[4], io[5], io[6], io[7]
    sat_x, sat_y = fio[0], fio[1]
    status = GO
    if clock[0] == 0.0:  # the clock starts here: the next deadline just after a plant's edge
        k0 = math.ceil((_now(ts) - clock[1] - clock[2]) / Ts)
        clock[0] = clock[1] + k0 * Ts + clock[2]
        io[3] = k0
    t0, k0, max_age = clock[0], io[3], clock[3]
    while n < stop:
        deadline = t0 + n * Ts
        _until(ts, deadline, clock[5])
        # read: the sample of the plant's edge before this deadline (a plant late to publish it
        # makes the tick late: it starts when it has both its deadline and its sample)
        mseq, got = _sample(a, f, mseq, k0 + n, clock[1] + (k0 + n) * Ts + max_age, ts, have, wd0, epoch, rs)
        if got != GO:
            status = got
            break
        t = _now(ts)
        lag = _count(t - deadline, n, Ts, pace, r_late)
        if lag == 2:
            status = OVERRUN
            break
        if lag == 1 and sup_on:  # a late tick: the supervisor's envelope rules hold their verdict a while
            late(par, st, n)
        age = t - have[3]  # the newest sample's: the plant alive and publishing on its clock
        if age > max_age:
            fio[6] = age
            status = STALE
            break
        wx, wy = have[5], have[6]  # the tick's own edge's sample when the ring has it
        rx, ry, fx, fy = ref[n, 0], ref[n, 1], uff[n, 0], uff[n, 1]  # update
        bx, by = _update(law, cxs, cys, rx, ry, wx, wy, sat_x, sat_y)
        ux, uy = fx + bx, fy + by
        if not (math.isfinite(ux) and math.isfinite(uy)):  # write: the driver's check and clamp
            fio[6], fio[7] = ux, uy
            status = NOT_FINITE
            break
        (sx, cx), (sy, cy) = _clamp(ux, lim), _clamp(uy, lim)
        clamps += cx + cy
        cseq = _command(a, f, cseq, epoch, n, sx, sy)  # the plant latches it when it sees it
        fio[2], fio[3], fio[4], fio[5] = wx, wy, sx, sy
        sat_x, sat_y = _sat(sx, ux), _sat(sy, uy)
        _record(rec, n, Ts, rx, ry, wx, wy, fx, fy, bx, by, sx, sy)
        n += 1
        io[0] = n  # published every tick: the run's own thread watches it for progress
        if _supervised(sup, io, fio, n, wx, wy, bx, by, sx != ux, sy != uy):
            status = SUPERVISED
            break
        if flags[0]:
            status = CANCELLED
            break
    io[0], io[1], io[4], io[5] = n, clamps, cseq, mseq
    fio[0], fio[1] = sat_x, sat_y
    return status


def eligible(loop) -> bool:
    """Whether :func:`run_ticks_shm` (lockstep) or :func:`run_ticks_shm_rt` (real time) can run
    ``loop``'s ticks: a :class:`drivers.zenoh_driver.ZenohDriver` as shipped on the loop's clock whose
    per-tick exchange is on the shared-memory link, and the controllers and supervisor of the
    product (and ``SCANCTL_SHM_COMPILED`` is not ``0``: :func:`plant_sim.sil.shm_fast.compiled_enabled`)."""
    from drivers.base import Driver
    from drivers.shm_link import ShmLink
    from drivers.zenoh_driver import ZenohDriver
    from scanctl.feedback.laws import AxisController
    from scanctl.runtime.supervisor import Supervisor

    drv = loop.driver
    if not compiled_enabled() or type(drv) is not ZenohDriver:
        return False
    if loop.settings.clock != drv.clock:
        return False
    link = drv.shm
    if drv.link != "shm" or type(link) is not ShmLink or type(drv).write is not Driver.write:
        return False
    v = vars(drv)
    read = drv._read_shm_lockstep if drv.clock == "lockstep" else drv._read_shm_latest
    if "write" in v or v.get("read") != read or v.get("_write") != link.write:
        return False
    if loop.feedback and not (type(loop.cx) is AxisController and type(loop.cy) is AxisController):
        return False
    return loop.supervisor is None or type(loop.supervisor) is Supervisor


class Compiled:
    """:func:`run_ticks_shm`'s (or, in real time, :func:`run_ticks_shm_rt`'s) arguments for one armed
    loop, the rare cases in Python, and the driver's and link's state synced back (the interface of
    :class:`scanctl.runtime.kernel.Compiled`).

    ``answers`` counts the plant's answers taken by compiled code, ``waits`` those Python waited
    for (the budget ran out, or the answer was not the expected measurement)."""

    def __init__(self, loop, flags: np.ndarray):
        drv = loop.driver
        self.loop, self.drv, self.link = loop, drv, drv.shm
        self.law, self.cxs, self.cys, self.sup, self.rec = loop_args(loop)
        self.a, self.f = self.link.seg.arrays()
        self.io = np.zeros(8, np.int64)
        self.fio = np.zeros(10)
        self.flags = flags
        self.waits = 0
        self.rings = 0
        self.realtime = drv.clock == "realtime"
        self.clock = np.zeros(12)
        self.have = np.zeros(9)

    @property
    def answers(self) -> int:
        return int(self.io[7]) if not self.realtime else 0

    @property
    def overruns(self) -> tuple[int, int, float]:
        """Real time: (late ticks, late in a row, the last lateness past the policy)."""
        return pace_overruns(self.clock) if self.realtime else (0, 0, 0.0)

    def start(self) -> None:
        """Take the driver's and the link's state (tick 0: the reset's measurement in hand)."""
        drv, link = self.drv, self.link
        self.fio[:] = (0.0, 0.0, *drv._have, *drv.last_command, 0.0, 0.0, 0.0, 0.0)
        if self.realtime:  # t0 = 0: run_ticks_shm_rt starts the clock after the plant's next edge
            from scanctl.runtime.loop import sample_lag

            lp, ls = self.loop, self.loop.settings
            self.io[:] = (0, drv.clamps, 0, 0, link._cseq, link._mseq, link.epoch, link._watchdog)
            self.clock[:] = (0.0, drv.sample_clock_t0_s, sample_lag(drv, lp.Ts), lp.max_sample_age_s, 0.0,
                             ls.spin_s, 0.0, 0.0, float(ls.overrun_policy == "fault"), ls.max_overruns,
                             ls.max_consecutive_overruns, 0.0)
            self.have[:5] = (*drv._have, -1.0, link.sample_time_s or 0.0, 0.0)
            self.have[5:] = self.have[:4]
            return
        pending = int(drv._have_tick != 0)
        self.io[:] = (0, drv.clamps, 0, pending, link._cseq, link._mseq, link.epoch, self.io[7])

    def warm(self) -> None:
        """Load (or, once per machine, compile) the machine code: a call that runs no tick."""
        self.start()
        self._call(0)
        self.sync()

    def _call(self, stop: int) -> int:
        lp, lim = self.loop, float(self.drv.limit_v)
        if self.realtime:
            return run_ticks_shm_rt(stop, lp.Ts, lp.u_ff, lp.w_ref, self.law, self.cxs, self.cys, lim,
                                    self.sup, self.rec, lp.rec.lateness, self.io, self.fio, self.flags,
                                    self.a, self.f, self.clock, self.have)
        return run_ticks_shm(stop, lp.Ts, lp.u_ff, lp.w_ref, self.law, self.cxs, self.cys, lim, self.sup,
                             self.rec, self.io, self.fio, self.flags, self.a, self.f, SPIN)

    def run(self, stop: int) -> int:
        if self.realtime:
            return self._run_rt(stop)
        while True:
            if self.drv._lost is not None:
                raise DriverFault(self.drv._lost)
            status = self._call(stop)
            if status == RING:
                self.rings += 1
                self.link._ring()
            elif status == WAIT:
                self._wait()
            else:
                return status

    def _run_rt(self, stop: int) -> int:
        """The whole real-time run in one call; the plant's refusal, its watchdog and its loss are
        :class:`drivers.base.DriverFault` as :meth:`drivers.shm_link.ShmLink.read_latest` raises them."""
        status = self._call(stop)
        where, seg = self.drv.where, self.link.seg
        if status == REFUSED:
            code = status_name(int(self.have[4]))
            raise DriverFault(f"{where} refused a command ({code}): {seg.read_text()}")
        if status == WATCHDOG:
            raise DriverFault(f"{where} reports {Status.WATCHDOG.name}: {seg.read_text()}")
        if status == STALE:
            why = self.drv._why_lost()
            if why is not None:  # a plant that died stops publishing: say that, not "stale"
                raise DriverFault(why)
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
        n = int(self.io[0])
        drv, link = self.drv, self.link
        f = self.fio.tolist()
        drv.clamps = int(self.io[1])
        drv.last_command = (f[4], f[5])
        link._cseq, link._mseq = int(self.io[4]), int(self.io[5])
        if self.realtime:
            h = self.have.tolist()
            drv._have = (h[5], h[6])
            if h[7] >= 0:
                link.sample_time_s = drv.sample_time_s = h[8]
                link._latest_t = time.perf_counter()
        else:
            pending = int(self.io[3])
            drv._have_tick, drv._have = n - pending, (f[2], f[3])
        self.loop.rec.n = n
        return n
