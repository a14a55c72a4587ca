"""The driver's end of the shared-memory link to a plant process (:mod:`plant_sim.sil.shm`).

:class:`ShmLink` does only the per tick: write the command mailbox, and read the measurement
mailbox — lockstep by spinning until the plant's answer of the tick is there, realtime by
taking the newest sample without waiting. Finding the plant, resetting it, its liveliness and
the status stay on Zenoh (:class:`drivers.zenoh_driver.ZenohDriver`, which owns this link).

A spinning read checks, every :data:`CHECK_EVERY` passes, that the plant is still there (the
driver's liveliness flag, the embedded process) and the reply timeout, so a plant that dies or
freezes is a :class:`DriverFault` / :class:`DriverTimeout` as on Zenoh, never a hang.

A lockstep loop whose driver is on this link runs its ticks compiled
(:mod:`scanctl.runtime.kernel_shm`): the same mailboxes written and read from compiled code, the
link's ``_cseq`` / ``_mseq`` kept in step, and :meth:`read_lockstep` called for every answer the
compiled spin does not take (an error reply, a silent or lost plant).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from drivers.base import DriverFault, DriverTimeout
from plant_sim.sil.shm import MIN_SPIN, SPIN_PASSES, WAIT_S, C, H, M, Segment, create_segment
from plant_sim.sil.shm_fast import compiled_enabled, ping_rounds
from plant_sim.sil.wire import Status, status_name

__all__ = ["CHECK_EVERY", "ShmLink"]

CHECK_EVERY = 4096  # spin passes between two checks of the plant and the clock (≈ 0.2-0.5 ms)


class ShmLink:
    """One segment, one driver. ``lost()`` returns why the plant is gone, else ``None``.

    Parameters
    ----------
    where : the plant, for messages.
    timeout_s : no answer this long (lockstep) or no new sample this long (realtime) → timeout.
    lost : called while spinning; a reason string ends the wait with :class:`DriverFault`.
    """

    def __init__(self, where: str, timeout_s: float, lost: Callable[[], str | None]):
        self.where = where
        self.timeout_s = float(timeout_s)
        self.lost = lost
        self.seg: Segment = create_segment()
        self.q, self.d = self.seg.q, self.seg.d
        self._ring = self.seg.cmd_bell.ring
        self.budget = SPIN_PASSES  # spin passes before blocking, adapted (below)
        self.epoch = 0
        self._cseq = 0
        self._mseq = 0
        self._watchdog = 0
        self.sample_time_s: float | None = None
        self._latest_t = time.perf_counter()

    @property
    def name(self) -> str:
        return self.seg.name

    @property
    def nonce(self) -> int:
        return self.q[H.NONCE]

    def started(self, epoch: int, t0: float | None) -> None:
        """The plant took the segment at its reset: epoch, and (realtime) its tick-0 time."""
        self.seg.unlink()  # the plant did already; in case it did not, nothing is left behind
        self.epoch = epoch
        self._mseq = self.q[M.SEQ]
        self._watchdog = self.q[H.WATCHDOG]
        self.sample_time_s = t0
        self._latest_t = time.perf_counter()

    def write(self, tick: int, ux: float, uy: float) -> None:
        q, d = self.q, self.d
        s = self._cseq
        q[C.SEQ] = s + 1
        q[C.EPOCH] = self.epoch
        q[C.TICK] = tick
        d[C.UX] = ux
        d[C.UY] = uy
        q[C.SEQ] = s + 2
        self._cseq = s + 2
        if q[C.WAITS]:
            self._ring()

    def read_lockstep(self, tick: int) -> tuple[float, float]:
        """Spin until the plant answered the command of ``tick - 1``: the measurement of ``tick``."""
        q, d = self.q, self.d
        last = self._mseq
        spins = 0
        wait = self.seg.meas_bell.wait
        t_wait = None
        while True:
            s1 = q[M.SEQ]
            if s1 != last and not s1 & 1:
                t, code, wx, wy = q[M.TICK], q[M.CODE], d[M.WX], d[M.WY]
                if q[M.SEQ] == s1:
                    self._mseq = last = s1
                    if t_wait is None and self.budget < SPIN_PASSES:
                        self.budget <<= 1  # answered within the spin: spin longer next time
                    if code:
                        raise DriverFault(f"{self.where} refused the command of tick {t} "
                                          f"({status_name(code)}): {self.seg.read_text()}")
                    if t == tick:
                        return wx, wy
                    if t > tick:
                        raise DriverFault(f"{self.where} answered tick {t}, the loop is at tick {tick}")
                continue
            spins += 1
            blocked = spins > self.budget
            if blocked:  # block until the plant rings (it spins on while it can)
                self.budget = max(self.budget >> 1, MIN_SPIN)
                q[M.WAITS] = 1
                if q[M.SEQ] == last:
                    wait(WAIT_S)
                q[M.WAITS] = 0
                spins = 0
            if blocked or spins % CHECK_EVERY == 0:
                why = self.lost()
                if why is not None:
                    raise DriverFault(why)
                now = time.monotonic()
                if t_wait is None:
                    t_wait = now
                elif now - t_wait > self.timeout_s:
                    raise DriverTimeout(f"{self.where}: no measurement of tick {tick} within "
                                        f"{self.timeout_s:g} s over shared memory (plant frozen or "
                                        f"overloaded)")

    def read_latest(self, tick: int, have: tuple[float, float]) -> tuple[float, float]:
        """Realtime: the newest sample (and its :attr:`sample_time_s`), without waiting."""
        q, d = self.q, self.d
        if q[H.WATCHDOG] != self._watchdog:
            raise DriverFault(f"{self.where} reports {Status.WATCHDOG.name}: {self.seg.read_text()}")
        for _ in range(64):
            s1 = q[M.SEQ]
            if s1 & 1:
                continue
            if s1 == self._mseq:
                break
            code, wx, wy, ts = q[M.CODE], d[M.WX], d[M.WY], d[M.T_SAMPLE]
            if q[M.SEQ] != s1:
                continue
            self._mseq = s1
            if code:
                raise DriverFault(f"{self.where} refused a command ({status_name(code)}): "
                                  f"{self.seg.read_text()}")
            self.sample_time_s = ts
            self._latest_t = time.perf_counter()
            return wx, wy
        why = self.lost()
        if why is not None:
            raise DriverFault(why)
        age = time.perf_counter() - self._latest_t
        if age > self.timeout_s:
            raise DriverTimeout(f"{self.where}: no new sample for {age:.3f} s at tick {tick} over shared "
                                f"memory (timeout {self.timeout_s:g} s)")
        return have

    def ping(self, n: int = 40) -> np.ndarray:
        """Round trips (s) of ``n`` pings through the header (the plant's thread echoes them), timed
        by compiled code when the plant spins for them (:func:`plant_sim.sil.shm_fast.ping_rounds`:
        no other thread of this process can hold the GIL inside a round trip), else here."""
        q = self.q
        out = np.empty(n)
        if compiled_enabled() and not q[C.WAITS]:
            a, _ = self.seg.arrays()
            got = ping_rounds(a, n, out, self.timeout_s)
            if got < n:
                raise DriverTimeout(f"{self.where}: no echo of shm ping {got} within {self.timeout_s:g} s")
            return out
        perf = time.perf_counter
        for i in range(n):
            p = q[H.PING] + 1
            t0 = perf()
            q[H.PING] = p
            if q[C.WAITS]:
                self._ring()
            spins = 0
            while q[H.PONG] != p:
                spins += 1
                if spins % CHECK_EVERY == 0 and perf() - t0 > self.timeout_s:
                    raise DriverTimeout(f"{self.where}: no echo of shm ping {i} within {self.timeout_s:g} s")
            out[i] = perf() - t0
        return out

    def close(self) -> None:
        """Tell the plant the exchange is over (its thread ends) and unmap. Safe to repeat."""
        if not self.seg.closed:
            self.q[H.CLOSED] = 1
            self.seg.close()
