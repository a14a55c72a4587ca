"""The realtime plant's time line: each command held from its arrival, for as long as it was held.

A DAC latches a command when it arrives and holds it until the next one; the tube integrates the
held voltage in continuous time, and the ADC samples at the period boundaries ``t_k = t0 + k Ts``.
:class:`HonestHold` integrates exactly that: the exact zero-order-hold solution of the modal model
(eq. 10; :func:`plant_sim.exact_zoh.advance`, closed form per mode, residual compliance and creep)
over every interval between two events — a command's arrival, a period boundary, the watchdog —
with the command that was held during it. The DAC, the amplifier and the hysteresis act once, at
the arrival (a held input repeats the same value: the play operators are idempotent for it).
"""

from __future__ import annotations

import numpy as np

from plant_sim.chain import PlantChain, quantiser
from plant_sim.exact_zoh import ExactModal

__all__ = ["HonestHold"]


class HonestHold:
    """Exact ZOH over the real intervals between events (times: ``perf_counter``, s).

    Parameters
    ----------
    chain : the plant chain (model, period, converters, noise, ADC); its tick is the index of
        the last boundary reached, and :meth:`sample` reads the output there through it.
    t0 : ``perf_counter`` time of tick 0.
    """

    def __init__(self, chain: PlantChain, t0: float):
        self.chain = chain
        self.exact = ExactModal.from_model(chain.model)
        self._s = np.zeros(self.exact.n_states)
        self._lsb = quantiser(chain.dac.bits, chain.limit_v)
        self.restart(t0)

    def restart(self, t0: float) -> None:
        """Tube at rest at ``t0`` (tick 0), nothing held (the chain's hysteresis reset by it)."""
        self.t0 = float(t0)
        self.t = 0.0  # the time the state is at, since t0 (relative: no loss to perf_counter's size)
        self._s[:] = 0.0
        self.held = (0.0, 0.0)  # the commanded volts held (as received)
        self._eff = (0.0, 0.0)  # what reaches the modes: after DAC, amplifier, hysteresis
        self._bw = (0.0, 0.0)  # the output at the last boundary reached

    def boundary_time(self, tick: int) -> float:
        return self.t0 + tick * self.chain.Ts

    def hold(self, ux: float, uy: float) -> None:
        """Latch a new command from the current time on (DAC, amplifier, hysteresis)."""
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

    def run_to(self, t: float) -> int:
        """Integrate to time ``t`` with the held command (never backwards); returns the boundaries
        crossed (the chain's tick advanced by as many; :meth:`sample` reads the last one's)."""
        ch, ex = self.chain, self.exact
        s, (mx, my) = self._s, self._eff
        t = t - self.t0
        Ts = ch.Ts
        crossed = 0
        nxt = (ch.tick + 1) * Ts
        while t >= nxt:
            ex.advance(s, nxt - self.t, mx, my)
            self.t = nxt
            ch.tick += 1
            crossed += 1
            nxt = (ch.tick + 1) * Ts
        if crossed:
            self._bw = ex.output(s)
        if t > self.t:
            ex.advance(s, t - self.t, mx, my)
            self.t = t
        return crossed

    def sample(self) -> tuple[float, float]:
        """The ADC reading at the last boundary reached (noise of that tick, quantised)."""
        ch = self.chain
        ch.plant.wx, ch.plant.wy = self._bw
        return ch.sample()
