"""The plant's compiled realtime loop over the shared-memory link: the honest time line, served.

:func:`serve_rt` is the realtime branch of :func:`plant_sim.sil.shm_serve.serve_shm`, compiled
and run without the GIL (the plant's Zenoh callbacks — the control queryable, status, ping — keep
running in Python threads) for a whole run in one call: a call from Python costs 100-200 µs,
5-10 periods at 50 kHz. Each pass reads the clock (:func:`plant_sim.atomics.now`, CLOCK_MONOTONIC,
``perf_counter``'s) and

- takes a new whole command (seqlock, as :func:`plant_sim.sil.shm_fast.serve_fast`) of the
  plant's epoch, of a tick after the last command's, finite and within ±limit: the time line is
  integrated to its arrival (the time it was seen) with the command held so far, then it is
  latched (:func:`plant_sim.sil.hold.run_to`, :func:`plant_sim.sil.hold.latch`: the arithmetic of
  :class:`plant_sim.sil.hold.HonestHold`, on its own arrays);
- at a period boundary passed (``now >= t0 + (tick + 1) Ts``) integrates to now and publishes the
  newest boundary's sample, stamped ``t0 + k Ts``, with its lateness and the boundaries it skipped
  counted into the arrays of :class:`plant_sim.sil.timing.TimingStats` (as
  :meth:`plant_sim.sil.server.PlantCore.poll`), after every boundary reached has put its own
  sample into the segment's sample ring (:func:`_to`: the skipped ones are in the ring);
- answers ``ping`` with ``pong``.

It returns to Python for everything else, which Python does as its own realtime path does and then
calls it again: :data:`SLOW` a command it does not take (another epoch, an old tick, out of range,
the first one after a watchdog trip: :meth:`~plant_sim.sil.server.PlantCore.accept` refuses or
applies it, with its reason or its log line), :data:`WATCHDOG` no command for ``watchdog_s`` after
one was seen (:meth:`~plant_sim.sil.server.PlantCore.poll` trips it), :data:`NOISE` the drawn
sensor noise about to run out, :data:`CLOSED` the driver's close, :data:`STOP` the server's stop
flag (set by a watcher thread from its stop event).

The handover is exact: the state the loop steps is the :class:`~plant_sim.sil.hold.HonestHold`'s
(``_s``, ``_f``, ``_k``), and the core's fields are loaded into small arrays before each call and
written back after it (:meth:`RtServe.sync`, also what a status asks for while the loop runs).
"""

from __future__ import annotations

import math
import threading

import numpy as np

from plant_sim.atomics import load_acquire, now, relax, store_release
from plant_sim.chain import PlantChain, Play, adc_step
from plant_sim.jit import njit
from plant_sim.sil.hold import F_BW, HonestHold, latch, run_to
from plant_sim.sil.shm import SEGMENT_BYTES, C, M
from plant_sim.sil.shm_fast import compiled_enabled, echo_ping, publish_ring, publish_sample

__all__ = ["STOP", "SLOW", "WATCHDOG", "NOISE", "CLOSED", "serve_rt", "RtServe", "rt_eligible", "warm"]

STOP, SLOW, WATCHDOG, NOISE, CLOSED = 0, 1, 2, 3, 4
# st (int64): the last command seq taken, the epoch, the last command's tick, the core's command
# count, the newest tick published, the watchdog tripped, the seq of a command returned SLOW, the
# commands the compiled loop took (the segment's C.FAST)
S_LAST, S_EPOCH, S_CMD_TICK, S_COMMANDS, S_PUBLISHED, S_TRIPPED, S_SEEN, S_FAST = range(8)
# fl (float64): t0, Ts, watchdog_s, the last command's time (CLOCK_MONOTONIC), when SLOW's was seen
L_T0, L_TS, L_WD, L_CMD_TIME, L_SEEN = range(5)
NO_TICK = -1  # plant_sim.sil.wire.NO_TICK: no command yet
C_EPOCH, C_SEQ, C_TICK, C_UX, C_UY, C_FAST = C.EPOCH, C.SEQ, C.TICK, C.UX, C.UY, C.FAST
M_CODE, M_EPOCH, M_SEQ, M_TICK = M.CODE, M.EPOCH, M.SEQ, M.TICK
M_T_SAMPLE, M_WX, M_WY = M.T_SAMPLE, M.WX, M.WY
FAST_EVERY = 1024  # commands between two stores of the C.FAST count while the loop runs


@njit
def _boundary(a, f, st, fl, hf, k, conv, noise, late, tc, tm, ts):
    """Publish boundary ``k``'s sample (``PlantCore.poll``: its noise, the ADC, ``t0 + k Ts``) and
    count its lateness and the boundaries skipped since the last one published."""
    t_k = fl[L_T0] + k * fl[L_TS]
    lat = now(ts) - t_k
    n = tc[0]
    late[n % late.size] = lat
    tc[0] = n + 1
    if lat > fl[L_TS]:
        tc[1] += 1
    if lat > tm[0]:
        tm[0] = lat
    tc[2] += k - st[S_PUBLISHED] - 1
    st[S_PUBLISHED] = k
    wx, wy = _reading(hf, k, conv, noise)
    publish_sample(a, f, st[S_EPOCH], k, wx, wy, t_k)


@njit
def _reading(hf, k, conv, noise):
    """The ADC's reading of the tube's output at boundary ``k`` (``hf``'s): that tick's noise,
    quantised (``PlantCore.poll``'s sample)."""
    wx, wy = hf[F_BW], hf[F_BW + 1]
    if k < noise.shape[0]:
        wx, wy = wx + noise[k, 0], wy + noise[k, 1]
    if conv[1]:
        wx, wy = adc_step(wx, conv[1], conv[2]), adc_step(wy, conv[1], conv[2])
    return wx, wy


@njit
def _to(a, f, st, fl, s, hf, hk, t, ex, conv, noise):
    """:func:`run_to` time ``t`` (s since t0) a boundary at a time, each boundary's sample into the
    sample ring as it is reached (a plant preempted for several periods publishes them all). The
    same arithmetic as one :func:`run_to` call: it steps to each boundary, then within the period."""
    Ts = fl[L_TS]
    while t >= (hk[0] + 1) * Ts:
        run_to(s, hf, hk, (hk[0] + 1) * Ts, Ts, ex)
        k = hk[0]
        wx, wy = _reading(hf, k, conv, noise)
        publish_ring(a, f, st[S_EPOCH], k, wx, wy, fl[L_T0] + k * Ts)
    run_to(s, hf, hk, t, Ts, ex)


@njit
def _command(a, f, last):
    """A new whole command → ``(seq, epoch, tick, ux, uy)``; seq ``last``: none there (or being
    rewritten: read again next pass)."""
    s1 = load_acquire(a, C_SEQ)
    if s1 == last or s1 & 1:
        return last, 0, 0, 0.0, 0.0
    ep, tk = load_acquire(a, C_EPOCH), load_acquire(a, C_TICK)
    ux, uy = load_acquire(f, C_UX), load_acquire(f, C_UY)
    if load_acquire(a, C_SEQ) != s1:
        return last, 0, 0, 0.0, 0.0
    return s1, ep & 0xFFFFFFFF, tk, ux, uy


@njit
def serve_rt(a, f, st, fl, stop, s, hf, hk, ex, conv, hyst, noise, late, tc, tm):
    """Serve the realtime exchange until Python is needed → ``STOP | SLOW | WATCHDOG | NOISE | CLOSED``.

    ``a, f`` the segment's words; ``st``, ``fl`` the core's fields (module constants ``S_*``,
    ``L_*``); ``stop[0]`` set by Python ends it; ``s, hf, hk`` the :class:`HonestHold`'s state,
    float state and tick, ``ex, conv, hyst`` its model, converters and play operators; ``noise``
    the chain's; ``late, tc, tm`` the :class:`TimingStats` arrays.
    """
    last, ctick = st[S_LAST], st[S_CMD_TICK]
    t0, Ts, lim = fl[L_T0], fl[L_TS], conv[4]
    T = noise.shape[0]
    ts = np.zeros(2, np.int64)
    idle = 0
    while True:
        if load_acquire(stop, 0):
            status = STOP
            break
        tn = now(ts)
        if int((tn - t0) / Ts) + 2 >= T:  # as PlantCore._integrate draws ahead
            status = NOISE
            break
        s1, ep, tk, ux, uy = _command(a, f, last)
        if s1 != last:
            if (st[S_TRIPPED] or ep != st[S_EPOCH] or tk <= ctick
                    or not (math.isfinite(ux) and math.isfinite(uy))
                    or not (-lim <= ux <= lim and -lim <= uy <= lim)):
                st[S_SEEN], fl[L_SEEN] = s1, tn
                status = SLOW  # accept() refuses it with its reason (or logs commands resumed)
                break
            _to(a, f, st, fl, s, hf, hk, tn - t0, ex, conv, noise)  # the command held so far, to its arrival
            latch(hf, conv, hyst, ux, uy)
            last, ctick, fl[L_CMD_TIME] = s1, tk, tn
            st[S_CMD_TICK] = tk  # (live: a status reads it)
            st[S_COMMANDS] += 1
            st[S_FAST] += 1
            if st[S_FAST] % FAST_EVERY == 0:
                store_release(a, C_FAST, st[S_FAST])
            idle = 0
        elif tn >= t0 + (hk[0] + 1) * Ts:
            _to(a, f, st, fl, s, hf, hk, tn - t0, ex, conv, noise)
        if hk[0] > st[S_PUBLISHED]:
            _boundary(a, f, st, fl, hf, hk[0], conv, noise, late, tc, tm, ts)
            idle = 0
        if echo_ping(a):
            status = CLOSED
            break
        if ctick != NO_TICK and not st[S_TRIPPED] and tn - fl[L_CMD_TIME] > fl[L_WD]:
            status = WATCHDOG  # poll() trips it: its log line, text and H.WATCHDOG
            break
        idle += 1
        relax(idle)
    st[S_LAST], st[S_CMD_TICK] = last, ctick
    return status


class RtServe:
    """:func:`serve_rt`'s arguments for one core and segment; the core's fields loaded and synced.

    ``inside`` is true while the compiled loop owns the time line (from a :meth:`serve`'s load to
    its sync, both under the core's lock): a status then reads the arrays (:meth:`sync`)."""

    def __init__(self, core, seg=None):
        self.core, self.line = core, core.line
        if seg is None:  # warm: a scratch segment
            self.a = np.zeros(SEGMENT_BYTES // 8, np.int64)
            self.f = self.a.view(np.float64)
        else:
            self.a, self.f = seg.arrays()
        self.st = np.zeros(8, np.int64)
        self.fl = np.zeros(5)
        self.stop = np.zeros(2, np.int64)  # [stop, done]
        self.inside = False

    def load(self, last: int) -> None:
        """The core's fields into the arrays (the core is then not to change until :meth:`sync`)."""
        c, line = self.core, self.line
        st = self.st
        st[:S_FAST] = (last, c.epoch, c.last_cmd_tick, c.commands, c.published, c.watchdog_tripped, -1)
        self.fl[:] = (line.t0, c.chain.Ts, c.opts.watchdog_s, c.last_cmd_time, 0.0)

    def sync(self) -> None:
        """The arrays into the core's fields (the time line's own state is shared: nothing to copy)."""
        c, st = self.core, self.st
        c.commands, c.published = int(st[S_COMMANDS]), int(st[S_PUBLISHED])
        c.last_cmd_tick, c.last_cmd_time = int(st[S_CMD_TICK]), float(self.fl[L_CMD_TIME])
        c.chain.tick = int(self.line._k[0])
        c.held = self.line.held
        c.overruns = c.timing.overruns

    def call(self) -> int:
        """:func:`serve_rt` on the arrays as they are (no load, no sync): its status."""
        line, tm = self.line, self.core.timing
        return serve_rt(self.a, self.f, self.st, self.fl, self.stop, line._s, line._f, line._k, line._ex,
                        line._conv, line._hyst, self.core.chain.noise, tm._late, tm._c, tm._m)

    def serve(self, last: int) -> tuple[int, int]:
        """Run the loop from the command seq ``last`` → ``(status, the last seq taken)``."""
        lock = self.core.lock
        with lock:
            self.load(last)
            self.inside = True
        try:
            status = self.call()
        finally:
            with lock:
                self.inside = False
                self.sync()
        self.a[C.FAST] = self.st[S_FAST]
        return status, int(self.st[S_LAST])

    def watch(self, stop: threading.Event) -> threading.Thread:
        """A thread that sets the stop flag when ``stop`` is set (ends when :meth:`close` is called)."""
        flag = self.stop

        def run() -> None:
            while not stop.wait(0.05):
                if flag[1]:
                    return
            flag[0] = 1

        t = threading.Thread(target=run, name="plant-shm-rt-stop", daemon=True)
        t.start()
        return t

    def close(self) -> None:
        """The watcher ends; the segment's views go (the mapping with the last of them)."""
        self.stop[1] = 1
        self.a = self.f = None


def rt_eligible(core) -> bool:
    """Whether :func:`serve_rt` can serve ``core``: realtime, reset, the core, chain and time line
    as shipped (no method replaced), the play operators :class:`plant_sim.chain.Play`."""
    from plant_sim.sil.server import PlantCore

    if not compiled_enabled() or not core.realtime or core.epoch is None:
        return False
    ch, line = core.chain, core.line
    if type(ch) is not PlantChain or type(line) is not HonestHold or set(vars(ch)) & {"sample"}:
        return False
    if set(vars(line)) & {"run_to", "hold", "sample"} or set(vars(core)) & {"accept", "poll", "_hold"}:
        return False
    if any(getattr(type(core), m) is not getattr(PlantCore, m) for m in ("accept", "poll", "_hold")):
        return False
    return ch.hyst is None or all(type(h) is Play for h in ch.hyst)


def warm(core) -> None:
    """Load (or, once per machine, compile) :func:`serve_rt` with the real call's types on a scratch
    segment, its stop flag set: it returns at its first pass, having touched nothing."""
    if not compiled_enabled() or core.line is None:
        return
    rt = RtServe(core)
    rt.stop[0] = 1
    rt.call()
