"""The plant's compiled fast path over the shared-memory link (lockstep; realtime:
:mod:`plant_sim.sil.shm_rt`).

:func:`serve_fast` spins on the command mailbox with the atomic loads of :mod:`plant_sim.atomics`
and, for every command on the fast path — the plant's epoch, the tick it is at, finite and within
±limit, so exactly the commands :meth:`plant_sim.sil.server.PlantCore.accept` would apply — runs
the plant chain's period as :class:`plant_sim.chain.PlantChain` does (:meth:`~PlantChain.advance`:
DAC, amplifier, the play operators, :func:`plant_sim.chain.plant_step`; then
:meth:`~PlantChain.sample`: the tick's sensor noise, the ADC) and publishes the measurement
(seqlock, release stores). Anything else returns to Python without taking the command
(:data:`SLOW`: :func:`plant_sim.sil.shm_serve.serve_shm` hands it to ``accept``, which refuses it
with its reason), as do a driver waiting on its doorbell (:data:`RING`), the driver's close
(:data:`CLOSED`), an idle spin (:data:`IDLE`: Python looks at its stop flag and blocks on the
command doorbell) and every :data:`CHUNK_COMMANDS` commands (:data:`CHUNK`: the core's counts
synced, the stop flag looked at). The chain's state arrays are stepped in place; :meth:`FastServe.sync` hands
the tick, the output and the command count back to the chain and the core.

``SCANCTL_SHM_COMPILED=0`` in the environment turns the compiled ends of the link off (this one in
the plant process, :mod:`scanctl.runtime.kernel_shm` in the driver's): every tick then takes the
Python path, with the same results — the baseline of ``bench/sil.py``, and a fallback.
"""

from __future__ import annotations

import math
import os

import numpy as np

from plant_sim.atomics import load_acquire, now, relax, store_release
from plant_sim.chain import ModalPlant, Play, adc_step, plant_step, tube_step
from plant_sim.jit import njit
from plant_sim.sil.shm import RING_SLOTS, SEGMENT_BYTES, C, H, M, R

__all__ = ["compiled_enabled", "ping_rounds", "publish_ring", "ring_sample", "IDLE", "SLOW", "RING", "CLOSED",
           "CHUNK", "CHUNK_COMMANDS",
           "IDLE_PASSES",
           "MIN_IDLE", "serve_fast", "FastServe", "fast_eligible", "warm"]

IDLE, SLOW, RING, CLOSED, CHUNK = 0, 1, 2, 3, 4
CHUNK_COMMANDS = 4096  # commands served before Python looks (its stop flag; the status's counts)
# the layout's word indices as plain ints (compiled code takes module-level constants)
C_EPOCH = C.EPOCH
C_SEQ = C.SEQ
C_TICK = C.TICK
C_UX = C.UX
C_UY = C.UY
H_CLOSED = H.CLOSED
H_PING = H.PING
H_PONG = H.PONG
M_CODE = M.CODE
M_EPOCH = M.EPOCH
M_SEQ = M.SEQ
M_TICK = M.TICK
M_T_SAMPLE = M.T_SAMPLE
M_WAITS = M.WAITS
M_WX = M.WX
M_WY = M.WY
R_BASE, R_SEQ, R_EPOCH, R_TICK = R.BASE, R.SEQ, R.EPOCH, R.TICK
R_WX, R_WY, R_T_SAMPLE = R.WX, R.WY, R.T_SAMPLE
IDLE_PASSES = 1 << 16  # idle spin passes before Python looks at its stop flag (≈ 1 ms, yielding)
MIN_IDLE = 256  # ... and after idle returns in a row (≈ 1-3 µs, then the doorbell)


@njit
def _period(plant, hyst, conv, ux, uy):
    """:meth:`PlantChain.advance`: DAC, amplifier, hysteresis, one exact-ZOH period → the output."""
    pip, pix, pd, xu, pout = plant
    ux, uy = tube_step(conv, hyst, ux, uy)
    return plant_step(pip, pix, pd, xu, pout, ux, uy)


@njit
def echo_ping(a):
    """Answer the driver's ping (pong = ping, :meth:`drivers.shm_link.ShmLink.ping`); true when the
    driver has closed the link."""
    p = load_acquire(a, H_PING)
    if p != load_acquire(a, H_PONG):
        store_release(a, H_PONG, p)
    return load_acquire(a, H_CLOSED) != 0


@njit
def publish_sample(a, f, ep, tick, wx, wy, t_sample):
    """The measurement mailbox, seqlock (odd while writing), code 0, the sample time ``t_sample``."""
    s = load_acquire(a, M_SEQ)
    store_release(a, M_SEQ, s + 1)
    store_release(a, M_EPOCH, ep)
    store_release(a, M_TICK, tick)
    store_release(f, M_WX, wx)
    store_release(f, M_WY, wy)
    store_release(a, M_CODE, 0)
    store_release(f, M_T_SAMPLE, t_sample)
    store_release(a, M_SEQ, s + 2)


@njit
def publish_ring(a, f, ep, tick, wx, wy, t_sample):
    """Tick ``tick``'s sample into its slot of the sample ring (a seqlock of its own)."""
    b = R_BASE + (tick % RING_SLOTS) * 8
    s = load_acquire(a, b + R_SEQ)
    store_release(a, b + R_SEQ, s + 1)
    store_release(a, b + R_EPOCH, ep)
    store_release(a, b + R_TICK, tick)
    store_release(f, b + R_WX, wx)
    store_release(f, b + R_WY, wy)
    store_release(f, b + R_T_SAMPLE, t_sample)
    store_release(a, b + R_SEQ, s + 2)


@njit
def ring_sample(a, f, ep, tick, out):
    """Tick ``tick``'s sample of the epoch ``ep`` from the sample ring into ``out = [w_x, w_y,
    t_sample]``; false when its slot holds another tick (not written, or overwritten since) or is
    being written."""
    b = R_BASE + (tick % RING_SLOTS) * 8
    s1 = load_acquire(a, b + R_SEQ)
    if s1 & 1:
        return False
    e, t = load_acquire(a, b + R_EPOCH), load_acquire(a, b + R_TICK)
    wx, wy, tsm = load_acquire(f, b + R_WX), load_acquire(f, b + R_WY), load_acquire(f, b + R_T_SAMPLE)
    if load_acquire(a, b + R_SEQ) != s1 or (e & 0xFFFFFFFF) != (ep & 0xFFFFFFFF) or t != tick:
        return False
    out[0], out[1], out[2] = wx, wy, tsm
    return True


@njit
def serve_fast(a, f, st, plant, hyst, noise, conv, pw, max_idle):
    """Serve fast-path commands until something else needs Python; returns ``IDLE | SLOW | RING |
    CLOSED | CHUNK`` (:data:`CHUNK_COMMANDS` served: Python syncs the counts, looks at its stop flag).

    ``st = [last command seq, epoch, tick, served]`` (int64, updated); ``conv = [dac_lsb, adc_lsb,
    adc_range, amp_gain, limit_v]``; ``pw = [w_x, w_y]`` the tube's output (updated); ``plant``,
    ``hyst`` as :func:`scanctl.runtime.kernel.run_ticks` takes them.
    """
    last, epoch, tick = st[0], st[1], st[2]
    adc_lsb, rng, lim = conv[1], conv[2], conv[4]
    T = noise.shape[0]
    ts = np.zeros(2, np.int64)
    status = IDLE
    idle = 0
    while idle < max_idle:
        s1 = load_acquire(a, C_SEQ)
        if s1 != last and not s1 & 1:
            ep, t = load_acquire(a, C_EPOCH), load_acquire(a, C_TICK)
            ux, uy = load_acquire(f, C_UX), load_acquire(f, C_UY)
            if load_acquire(a, C_SEQ) != s1:
                continue  # overwritten while read: read again
            if ((ep & 0xFFFFFFFF) != epoch or t != tick or not (math.isfinite(ux) and math.isfinite(uy))
                    or not (-lim <= ux <= lim and -lim <= uy <= lim)):
                status = SLOW  # accept() refuses it, with its reason
                break
            wx, wy = _period(plant, hyst, conv, ux, uy)
            pw[0], pw[1] = wx, wy
            tick += 1
            if tick < T:
                wx, wy = wx + noise[tick, 0], wy + noise[tick, 1]
            if adc_lsb:
                wx, wy = adc_step(wx, adc_lsb, rng), adc_step(wy, adc_lsb, rng)
            publish_sample(a, f, ep, tick, wx, wy, now(ts))
            last = s1
            st[3] += 1
            idle = 0
            if load_acquire(a, M_WAITS):
                status = RING
                break
            if st[3] >= CHUNK_COMMANDS:
                status = CHUNK
                break
            continue
        if echo_ping(a):
            status = CLOSED
            break
        idle += 1
        relax(idle)
    st[0], st[2] = last, tick
    return status


@njit
def ping_rounds(a, n, out, timeout_s):
    """``n`` round trips through the header's ping and pong words (the plant's serving thread echoes
    them), each timed (s) into ``out`` from compiled code, which holds no GIL: another thread of the
    caller's process (a log line read, a Zenoh callback) never sits inside one. Returns the pings
    echoed: ``n``, or the index of the first one not echoed within ``timeout_s``."""
    ts = np.zeros(2, np.int64)
    for i in range(n):
        p = load_acquire(a, H_PING) + 1
        t0 = now(ts)
        store_release(a, H_PING, p)
        while load_acquire(a, H_PONG) != p:
            if now(ts) - t0 > timeout_s:
                return i
        out[i] = now(ts) - t0
    return n


def warm() -> None:
    """Load (or, once per machine, compile: ≈ 2-3 s) :func:`serve_fast` on scratch arrays of the
    real call's types, so that the first command over shm is not answered a compile late (the
    driver's reply timeout is 0.5 s by default). A call that serves nothing."""
    if not compiled_enabled():
        return
    a = np.zeros(SEGMENT_BYTES // 8, np.int64)
    i, z = np.zeros(3, np.int64), np.zeros(4)
    hyst = (False, np.zeros(7), *(np.zeros(0),) * 3, np.zeros(7), *(np.zeros(0),) * 3)
    serve_fast(a, a.view(np.float64), np.zeros(4, np.int64), (i, i[:2].copy(), z[:2].copy(), z, z.copy()),
               hyst, np.zeros((1, 2)), np.zeros(5), np.zeros(2), 1)


def compiled_enabled() -> bool:
    """Whether the compiled ends of the shm link may run (``SCANCTL_SHM_COMPILED`` is not ``0``)."""
    return os.environ.get("SCANCTL_SHM_COMPILED", "1").strip() != "0"


def fast_eligible(core) -> bool:
    """Whether the compiled path can serve ``core``: lockstep, the chain and tube as shipped."""
    from plant_sim.chain import PlantChain

    ch = core.chain
    if not compiled_enabled() or core.realtime:
        return False
    if type(ch) is not PlantChain or type(ch.plant) is not ModalPlant:
        return False
    if set(vars(ch)) & {"advance", "sample", "apply", "measure"}:
        return False
    return ch.hyst is None or all(type(h) is Play for h in ch.hyst)


class FastServe:
    """:func:`serve_fast`'s arguments for one core and segment, and the state synced back."""

    def __init__(self, core, seg):
        ch = core.chain
        p = ch.plant
        self.core, self.chain, self.seg = core, ch, seg
        self.a, self.f = seg.arrays()
        self.plant = (*p.csr, p._buf[0], p._buf[1])
        h = ch.hyst
        self.hyst = ((True, h[0].hs, h[0].z, h[0].r, h[0].p, h[1].hs, h[1].z, h[1].r, h[1].p) if h is not None
                     else (False, np.zeros(7), *(np.zeros(0),) * 3, np.zeros(7), *(np.zeros(0),) * 3))
        self.conv = np.array([ch._dac_lsb, ch._adc_lsb, ch._range, ch._gain, core.limit_v], float)
        self.st = np.zeros(4, np.int64)
        self.pw = np.zeros(2)
        self.served = 0  # commands the compiled path answered (also in the segment's C.FAST word)
        self.idle = IDLE_PASSES

    def serve(self, last: int) -> tuple[int, int]:
        """Run the fast path from the command seq ``last`` → ``(status, the last seq taken)``.

        The idle spin before an ``IDLE`` return is :data:`IDLE_PASSES` after a call that served a
        command, and a quarter of the last one (down to :data:`MIN_IDLE`) after one that did not:
        an idle plant spends its time blocked on the doorbell, not spinning between two waits."""
        ch, core = self.chain, self.core
        if core.epoch is None:
            return SLOW, last
        self.st[:] = (last, core.epoch, ch.tick, 0)
        self.pw[:] = (ch.plant.wx, ch.plant.wy)
        status = serve_fast(self.a, self.f, self.st, self.plant, self.hyst, ch.noise, self.conv, self.pw,
                            self.idle)
        n = int(self.st[3])
        self.idle = IDLE_PASSES if n else max(self.idle >> 2, MIN_IDLE)
        if n:
            ch.tick = int(self.st[2])
            ch.plant.wx, ch.plant.wy = float(self.pw[0]), float(self.pw[1])
            core.commands += n
            self.served += n
            self.a[C.FAST] = self.served
        return status, int(self.st[0])

    def close(self) -> None:
        self.a = self.f = None
