"""The realtime plant's time line: each command held from its arrival, for as long as it was held.

A DAC latches a command when it arrives and holds it until the next one; the tube integrates the
held voltage in continuous time, and the ADC samples at the period boundaries ``t_k = t0 + k Ts``.
:class:`HonestHold` integrates exactly that: the exact zero-order-hold solution of the modal model
(eq. 10) over every interval between two events (a command's arrival, a period boundary, the
watchdog), with the command that was held during it.

The time line is counted in sub-steps ``h = Ts / K``: an arrival is placed on the nearest
sub-step (an error of at most ``h / 2``: 78 ns at 50 kHz with the default ``K = 128``, below the
time a spinning Python thread takes to notice it), and the exact update over ``j`` sub-steps is
``G(j h) = G(h)^j`` with ``G(h) = expm([[A, B], [0, 0]] h)`` (a matrix exponential of a sum of
equal commuting steps, so exact up to rounding). ``G(h)`` is :class:`plant_sim.chain.ModalPlant`'s
exact ZOH at period ``h`` — modes, residual compliance and creep — and a whole period uses the
chain's own period matrix. The DAC, the amplifier and the hysteresis act once, at the arrival
(a held input repeats the same value: the play operators are idempotent for it).
"""

from __future__ import annotations

import numpy as np

from plant_sim.chain import ModalPlant, PlantChain, quantiser

__all__ = ["SUBSTEPS", "HonestHold"]

SUBSTEPS = 128  # sub-steps per period: the resolution of an arrival time


class HonestHold:
    """Exact ZOH over the real intervals between events, on the sub-step grid of one period.

    Parameters
    ----------
    chain : the plant chain (model, period, converters, noise, ADC); its tick is the index of
        the last boundary reached, and :meth:`PlantChain.sample` reads the output there.
    t0 : ``perf_counter`` time of tick 0.
    substeps : sub-steps per period ``K``.
    """

    def __init__(self, chain: PlantChain, t0: float, substeps: int = SUBSTEPS):
        self.chain = chain
        self.K = int(substeps)
        Ts = chain.Ts
        self.h = Ts / self.K
        sub = ModalPlant(chain.model, self.h, chain.model.creep)
        full = chain.plant  # the period's own exact matrices
        n2 = full.n2
        G = np.eye(n2 + 2)
        G[:n2, :n2], G[:n2, n2:] = sub.A, sub.B
        Gj = np.eye(n2 + 2)
        self._M = [None] * (self.K + 1)
        for j in range(1, self.K):
            Gj = Gj @ G
            A, B = Gj[:n2, :n2], Gj[:n2, n2:]
            self._M[j] = np.block([[A, B], [full.C @ A, full.C @ B]])
        self._M[self.K] = full.M
        self.n2 = n2
        self._xu = np.zeros(n2 + 2)
        self._out = np.zeros(n2 + 2)
        self._lsb = quantiser(chain.dac.bits, chain.limit_v)
        self.restart(t0)

    def restart(self, t0: float) -> None:
        """Tube at rest at ``t0`` (tick 0), nothing held (the chain's hysteresis reset by it)."""
        self.t0 = float(t0)
        self.pos = 0  # sub-steps since t0 the state is at
        self._xu[:] = 0.0
        self.held = (0.0, 0.0)  # the commanded volts held (as received)
        self._eff = (0.0, 0.0)  # what reaches the modes: after DAC, amplifier, hysteresis
        self.wx = self.wy = 0.0
        self._bx = self._by = 0.0  # the output at the last boundary reached

    def position(self, t: float) -> int:
        """The sub-step nearest to ``perf_counter`` time ``t`` (never before the state)."""
        return max(self.pos, int(round((t - self.t0) / self.h)))

    def boundary_time(self, tick: int) -> float:
        return self.t0 + tick * self.chain.Ts

    def hold(self, ux: float, uy: float) -> None:
        """Latch a new command from the current position on (DAC, amplifier, hysteresis)."""
        lsb = self._lsb
        if lsb:
            ux, uy = round(ux / lsb) * lsb, round(uy / lsb) * lsb
        g = self.chain.dac.amp_gain
        h = self.chain.hyst
        ex, ey = ux * g, uy * g
        if h is not None:
            ex, ey = h[0].step(ex), h[1].step(ey)
        self.held = (ux, uy)
        self._eff = (ex, ey)

    def _step(self, j: int) -> None:
        xu, out = self._xu, self._out
        xu[self.n2], xu[self.n2 + 1] = self._eff
        np.dot(self._M[j], xu, out=out)
        self.wx, self.wy = float(out[self.n2]), float(out[self.n2 + 1])
        self._xu, self._out = out, xu
        self.pos += j

    def run_to(self, pos: int) -> int:
        """Integrate to sub-step ``pos`` with the held command; returns the boundaries crossed
        (the chain's tick advanced by as many; :meth:`sample` reads the last one's output)."""
        K, ch = self.K, self.chain
        crossed = 0
        nxt = (ch.tick + 1) * K
        while pos >= nxt:
            self._step(nxt - self.pos)
            ch.tick += 1
            crossed += 1
            nxt += K
        if crossed:
            self._bx, self._by = self.wx, self.wy
        if pos > self.pos:
            self._step(pos - self.pos)
        return crossed

    def sample(self) -> tuple[float, float]:
        """The ADC reading at the last boundary reached (noise of that tick, quantised)."""
        ch = self.chain
        ch.plant.wx, ch.plant.wy = self._bx, self._by
        return ch.sample()
