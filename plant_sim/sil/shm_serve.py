"""The plant's end of the shared-memory link: one thread spinning on the command mailbox.

Lockstep: every new command (its seqlock ``seq`` changed, and is even) goes through the same
:meth:`PlantCore.accept` as a Zenoh one — checks, the chain's period step — and its measurement
(or error) goes into the measurement mailbox. Realtime: the thread keeps the honest time line
itself: a new command is latched at the time it is seen (:meth:`PlantCore.accept` stamps its
arrival), each period boundary's sample is published with its sample time ``t0 + k Ts``, and
the watchdog drives the outputs to zero when commands stop (also when the driver's process is
gone: a dead driver sends nothing). The thread answers the header's ``ping`` with ``pong``.

Lockstep, when the chain is the shipped one (:func:`plant_sim.sil.shm_fast.fast_eligible`), the
spin and every in-order command run compiled (:mod:`plant_sim.sil.shm_fast`); the thread comes
back here for everything else — a command ``accept`` refuses, a doorbell to ring, the driver's
close, and an idle spin, after which it blocks on the command doorbell as below.

Realtime, likewise (:func:`plant_sim.sil.shm_rt.rt_eligible`), the thread spends the whole run in
one compiled call (:mod:`plant_sim.sil.shm_rt`: the time line, the commands, the boundaries'
samples, ping), and comes back here only for a command ``accept`` must see (refused, or the first
after a watchdog trip), the watchdog, more sensor noise, the driver's close and the stop event.

Lockstep: after :data:`plant_sim.sil.shm.SPIN_PASSES` idle passes the thread blocks on the command
doorbell (the driver rings it), so an idle plant, or one sharing a loaded core with its driver,
does not spin away the CPU the driver needs. Realtime: the thread spins without blocking — it
keeps the time line, and a command is latched when it is seen (an isolated core is its place).
"""

from __future__ import annotations

import threading
import time

from plant_sim.sil import shm_fast, shm_rt
from plant_sim.sil.shm import MIN_SPIN, SPIN_PASSES, WAIT_S, C, H, M, Segment

__all__ = ["publish", "serve_shm"]


def publish(seg: Segment, epoch: int, tick: int, wx: float, wy: float, code: int, t_sample: float,
            text: str = "") -> None:
    """Write the measurement mailbox (seqlock: odd while writing)."""
    q, d = seg.q, seg.d
    s = q[M.SEQ]
    q[M.SEQ] = s + 1
    if code:
        seg.write_text(text)
    q[M.EPOCH] = epoch
    q[M.TICK] = tick
    d[M.WX] = wx
    d[M.WY] = wy
    q[M.CODE] = code
    d[M.T_SAMPLE] = t_sample
    q[M.SEQ] = s + 2


def serve_shm(core, seg: Segment, stop: threading.Event) -> None:
    """Serve ``core``'s per-tick exchange over ``seg`` until ``stop`` is set or the driver closes."""
    if not core.realtime and shm_fast.fast_eligible(core):
        return _serve_compiled(core, seg, stop)
    if core.realtime and shm_rt.rt_eligible(core):
        return _serve_rt(core, seg, stop)
    q, d = seg.q, seg.d
    realtime = core.realtime
    accept = core.accept
    perf = time.perf_counter
    ring = seg.meas_bell.ring
    last = q[C.SEQ]
    idle = 0
    dozed = False
    budget = SPIN_PASSES  # spin passes before blocking, adapted as the driver's
    next_boundary = core.next_deadline() if realtime else 0.0
    while True:
        s1 = q[C.SEQ]
        if s1 != last and not s1 & 1:
            epoch, tick, ux, uy = q[C.EPOCH], q[C.TICK], d[C.UX], d[C.UY]
            if q[C.SEQ] != s1:
                continue  # overwritten while read: read again
            if not dozed and budget < SPIN_PASSES:
                budget <<= 1  # it came within the spin: spin longer next time
            last, idle, dozed = s1, 0, False
            code, text, t, wx, wy = accept(epoch & 0xFFFFFFFF, tick, ux, uy)
            if code or not realtime:
                publish(seg, epoch, t, wx, wy, code, 0.0 if code else perf(), text)
                if q[M.WAITS]:
                    ring()
            continue
        if realtime and perf() >= next_boundary:
            _poll(core, seg)
            next_boundary = core.next_deadline()
            continue
        p = q[H.PING]
        if p != q[H.PONG]:
            q[H.PONG] = p
        idle += 1
        if idle & 1023 == 0 and (stop.is_set() or q[H.CLOSED]):
            return
        if idle > budget and not realtime:  # lockstep: block until the driver rings
            budget = max(budget >> 1, MIN_SPIN)
            dozed = True
            _doze(seg, last)
            idle = 1023  # and look at stop and closed at once


def _serve_compiled(core, seg: Segment, stop: threading.Event) -> None:
    """Lockstep through the compiled path (:mod:`plant_sim.sil.shm_fast`); the rest here."""
    q = seg.q
    ring = seg.meas_bell.ring
    fast = shm_fast.FastServe(core, seg)
    last = q[C.SEQ]
    while True:
        got, last = fast.serve(last)
        if got == shm_fast.RING:
            ring()
        elif got == shm_fast.CHUNK:
            if stop.is_set():
                return
        elif got == shm_fast.IDLE:
            if stop.is_set() or q[H.CLOSED]:
                return
            _doze(seg, last)
        elif got == shm_fast.CLOSED:
            return
        else:  # SLOW: a command the fast path does not take goes through accept, which refuses it
            taken = _accept_one(core, seg, last)
            if taken == last:  # nothing whole there (a plant not reset, a command being rewritten)
                _doze(seg, last)
            last = taken


def _poll(core, seg: Segment) -> None:
    """Realtime: :meth:`PlantCore.poll` now (watchdog, time line); the new boundary's sample, the
    watchdog's text and count published."""
    with core.lock:
        msg, got = core.poll(time.perf_counter())
    if got is not None:
        publish(seg, core.epoch, got[0], got[1], got[2], 0, got[3])
    if msg is not None:  # sticky, unlike a mailbox a newer sample overwrites
        seg.write_text(core.last_error or "watchdog")
        seg.q[H.WATCHDOG] += 1


def _serve_rt(core, seg: Segment, stop: threading.Event) -> None:
    """Realtime through the compiled loop (:mod:`plant_sim.sil.shm_rt`); the rare cases here."""
    rt = shm_rt.RtServe(core, seg)
    rt.watch(stop)
    core.rt_serve = rt
    last = seg.q[C.SEQ]
    try:
        while True:
            got, last = rt.serve(last)
            if got in (shm_rt.STOP, shm_rt.CLOSED):
                return
            if got == shm_rt.SLOW:  # accept refuses it with its reason, or latches it from when seen
                seen = rt.fl[shm_rt.L_SEEN] if seg.q[C.SEQ] == rt.st[shm_rt.S_SEEN] else None
                last = _accept_one(core, seg, last, seen)
            elif got == shm_rt.WATCHDOG:
                _poll(core, seg)
            elif got == shm_rt.NOISE:
                with core.lock:
                    core._integrate(time.perf_counter())  # draws the noise ahead
    finally:
        core.rt_serve = None
        rt.close()


def _accept_one(core, seg: Segment, last: int, now: float | None = None) -> int:
    """The new command (if one is there, whole) through :meth:`PlantCore.accept` (realtime: seen at
    ``now``) and its answer (lockstep) or error published, as :func:`serve_shm` does; returns the
    command seq now taken."""
    q, d = seg.q, seg.d
    s1 = q[C.SEQ]
    if s1 == last or s1 & 1:
        return last
    epoch, tick, ux, uy = q[C.EPOCH], q[C.TICK], d[C.UX], d[C.UY]
    if q[C.SEQ] != s1:
        return last  # overwritten while read: the next pass reads it again
    code, text, t, wx, wy = core.accept(epoch & 0xFFFFFFFF, tick, ux, uy, now)
    if code or not core.realtime:
        publish(seg, epoch, t, wx, wy, code, 0.0 if code else time.perf_counter(), text)
        if q[M.WAITS]:
            seg.meas_bell.ring()
    return s1


def _doze(seg: Segment, last: int) -> None:
    """Lockstep, idle: say so, look once more, wait on the command doorbell (≤ WAIT_S)."""
    q = seg.q
    q[C.WAITS] = 1
    if q[C.SEQ] == last and q[H.PING] == q[H.PONG]:
        seg.cmd_bell.wait(WAIT_S)
    q[C.WAITS] = 0
