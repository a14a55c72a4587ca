"""The plant's end of the shared-memory link: one thread spinning on the command mailbox.

Lockstep: every new command (its seqlock ``seq`` changed, and is even) goes through the same
:meth:`PlantCore.accept` as a Zenoh one — checks, the chain's period step — and its measurement
(or error) goes into the measurement mailbox. Realtime: the thread keeps the honest time line
itself: a new command is latched at the time it is seen (:meth:`PlantCore.accept` stamps its
arrival), each period boundary's sample is published with its sample time ``t0 + k Ts``, and
the watchdog drives the outputs to zero when commands stop (also when the driver's process is
gone: a dead driver sends nothing). The thread answers the header's ``ping`` with ``pong``.

Spinning costs a core; when no command came for a while the thread backs off (``sleep(0)``,
then short sleeps), so an idle plant does not burn one. The first command after an idle spell
waits for that back-off (≤ 1 ms), which lockstep does not mind and a realtime job never meets
(it commands every period).
"""

from __future__ import annotations

import os
import threading
import time

from plant_sim.sil.shm import C, H, M, Segment

__all__ = ["SPIN_BEFORE_YIELD", "SPIN_BEFORE_SLEEP", "publish", "serve_shm"]

SPIN_FLAT = 200  # idle passes spinning flat out before each pass also yields the CPU
SPIN_BEFORE_YIELD = 20_000  # idle passes spinning flat out (≈ 1-2 ms of Python)
SPIN_BEFORE_SLEEP = 200_000  # then sleep(0) passes; then 1 ms sleeps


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
    q, d = seg.q, seg.d
    realtime = core.realtime
    accept, lock, poll = core.accept, core.lock, core.poll
    perf, sleep, yield_cpu = time.perf_counter, time.sleep, os.sched_yield
    last = q[C.SEQ]
    idle = 0
    next_boundary = core.next_deadline() if realtime else 0.0
    while True:
        s1 = q[C.SEQ]
        if s1 != last and not s1 & 1:
            epoch, tick, ux, uy = q[C.EPOCH], q[C.TICK], d[C.UX], d[C.UY]
            if q[C.SEQ] != s1:
                continue  # overwritten while read: read again
            last, idle = s1, 0
            code, text, t, wx, wy = accept(epoch & 0xFFFFFFFF, tick, ux, uy)
            if code or not realtime:
                publish(seg, epoch, t, wx, wy, code, 0.0 if code else perf(), text)
            continue
        if realtime and perf() >= next_boundary:
            with lock:
                msg, got = poll(perf())
            if got is not None:
                publish(seg, core.epoch, got[0], got[1], got[2], 0, got[3])
            if msg is not None:  # sticky, unlike a mailbox a newer sample overwrites
                seg.write_text(core.last_error or "watchdog")
                q[H.WATCHDOG] += 1
            next_boundary = core.next_deadline()
            continue
        p = q[H.PING]
        if p != q[H.PONG]:
            q[H.PONG] = p
        idle += 1
        if idle > SPIN_FLAT:
            yield_cpu()  # a waiting peer on this core gets it now, not after a time slice
        if idle & 1023 == 0:
            if stop.is_set() or q[H.CLOSED]:
                return
            if idle > SPIN_BEFORE_SLEEP and not realtime:
                sleep(1e-3)
            elif idle > SPIN_BEFORE_YIELD:
                sleep(0)
