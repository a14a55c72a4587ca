"""The realtime plant's time line: each command held from its arrival, for as long as it was held.

A DAC latches a command when it arrives and holds it until the next one; the tube integrates the
held voltage in continuous time, and the ADC samples at the period boundaries ``t_k = t0 + k Ts``.
:class:`HonestHold` integrates exactly that: the exact zero-order-hold solution of the modal model
(eq. 10; :func:`plant_sim.exact_zoh.advance`, closed form per mode, residual compliance and creep)
over every interval between two events — a command's arrival, a period boundary, the watchdog —
with the command that was held during it. The DAC, the amplifier and the hysteresis act once, at
the arrival (a held input repeats the same value: the play operators are idempotent for it).

The arithmetic is compiled, once: :func:`run_to` (the time line to a time, crossing boundaries)
and :func:`latch` (a new command through the DAC, the amplifier and the play operators) step the
state arrays of a :class:`HonestHold` in place, and are what both its Python methods and the
plant's compiled realtime loop over shared memory (:func:`plant_sim.sil.shm_fast.serve_rt`) call:
the two cannot drift, and either can take over from the other at any event, exactly.
"""

from __future__ import annotations

import numpy as np

from plant_sim.chain import PlantChain, tube_step
from plant_sim.exact_zoh import ExactModal, advance, output
from plant_sim.jit import njit

__all__ = ["HonestHold", "run_to", "latch", "hyst_args", "conv_args", "F_T", "F_EFF", "F_BW", "F_HELD"]

# the float state of a time line, ``HonestHold._f``: the time it is at (s since t0), what reaches
# the modes (x, y: after DAC, amplifier, hysteresis), the output at the last boundary reached (x, y),
# the commanded volts held (x, y: as received)
F_T, F_EFF, F_BW, F_HELD = 0, 1, 3, 5


@njit
def run_to(s, f, k, t, Ts, ex) -> int:
    """Integrate the state ``s`` to time ``t`` (s since t0) with the held command (never backwards);
    returns the boundaries crossed. ``f`` the float state (:data:`F_T` ...), ``k = [tick]`` the last
    boundary reached (both updated); ``ex = (omega, zeta, b, n_held, tau, frac, c, d)``
    (:class:`plant_sim.exact_zoh.ExactModal`'s arrays)."""
    om, ze, b, nh, tau, fr, c, d = ex
    mx, my = f[F_EFF], f[F_EFF + 1]
    crossed = 0
    nxt = (k[0] + 1) * Ts
    while t >= nxt:
        advance(s, nxt - f[F_T], mx, my, om, ze, b, nh, tau, fr)
        f[F_T] = nxt
        k[0] += 1
        crossed += 1
        nxt = (k[0] + 1) * Ts
    if crossed:
        f[F_BW], f[F_BW + 1] = output(s, c, d, nh)
    if t > f[F_T]:
        advance(s, t - f[F_T], mx, my, om, ze, b, nh, tau, fr)
        f[F_T] = t
    return crossed


@njit
def latch(f, conv, hyst, ux, uy) -> None:
    """Latch ``(ux, uy)`` (V) into the float state ``f`` from its time on: DAC quantisation (``rint``:
    half to even, as ``round``), amplifier gain, the play operators (:func:`plant_sim.chain.tube_step`).
    ``conv = [dac_lsb, adc_lsb, adc_range, amp_gain, limit_v]``; ``hyst`` as
    :class:`plant_sim.sil.shm_fast.FastServe` makes it (``hyst[0]``: there are play operators)."""
    f[F_HELD], f[F_HELD + 1] = ux, uy
    ex, ey = tube_step(conv, hyst, ux, uy)
    f[F_EFF], f[F_EFF + 1] = ex, ey


def hyst_args(chain: PlantChain) -> tuple:
    """The chain's play operators as :func:`latch` takes them (their own arrays: stepped in place)."""
    h = chain.hyst
    if h is None:
        return (False, np.zeros(7), *(np.zeros(0),) * 3, np.zeros(7), *(np.zeros(0),) * 3)
    return (True, h[0].hs, h[0].z, h[0].r, h[0].p, h[1].hs, h[1].z, h[1].r, h[1].p)


def conv_args(chain: PlantChain, limit_v: float) -> np.ndarray:
    """``[dac_lsb, adc_lsb, adc_range, amp_gain, limit_v]`` of the chain."""
    return np.array([chain._dac_lsb, chain._adc_lsb, chain._range, chain._gain, limit_v], float)


class HonestHold:
    """Exact ZOH over the real intervals between events (times: ``perf_counter``, s).

    Parameters
    ----------
    chain : the plant chain (model, period, converters, noise, ADC); its tick is the index of
        the last boundary reached (kept in ``_k`` and copied to the chain after each step), and
        :meth:`sample` reads the output there through it.
    t0 : ``perf_counter`` time of tick 0.
    """

    def __init__(self, chain: PlantChain, t0: float):
        self.chain = chain
        self.exact = e = ExactModal.from_model(chain.model)
        self._ex = (e.omega, e.zeta, e.b, e.n_held, e.tau, e.frac, e.c, e.d)
        self._s = np.zeros(e.n_states)
        self._f = np.zeros(7)  # F_T, F_EFF (2), F_BW (2), F_HELD (2)
        self._k = np.zeros(1, np.int64)  # the last boundary reached
        self._conv = conv_args(chain, chain.limit_v)
        self._hyst = hyst_args(chain)
        self.restart(t0)

    def restart(self, t0: float) -> None:
        """Tube at rest at ``t0`` (tick 0), nothing held (the chain's hysteresis reset by it)."""
        self.t0 = float(t0)  # the state's time is kept since t0 (no loss to perf_counter's size)
        self._s[:] = 0.0
        self._f[:] = 0.0
        self._k[0] = 0
        self.chain.tick = 0

    @property
    def t(self) -> float:
        """The time the state is at, s since t0."""
        return float(self._f[F_T])

    @property
    def held(self) -> tuple[float, float]:
        """The commanded volts held (as received)."""
        return float(self._f[F_HELD]), float(self._f[F_HELD + 1])

    def boundary_time(self, tick: int) -> float:
        return self.t0 + tick * self.chain.Ts

    def hold(self, ux: float, uy: float) -> None:
        """Latch a new command from the current time on (DAC, amplifier, hysteresis: :func:`latch`)."""
        latch(self._f, self._conv, self._hyst, float(ux), float(uy))

    def run_to(self, t: float) -> int:
        """Integrate to time ``t`` with the held command (never backwards; :func:`run_to`); returns
        the boundaries crossed (the chain's tick advanced by as many; :meth:`sample` reads the last
        one's)."""
        crossed = run_to(self._s, self._f, self._k, t - self.t0, self.chain.Ts, self._ex)
        self.chain.tick = int(self._k[0])
        return crossed

    def sample(self) -> tuple[float, float]:
        """The ADC reading at the last boundary reached (noise of that tick, quantised)."""
        ch = self.chain
        ch.plant.wx, ch.plant.wy = float(self._f[F_BW]), float(self._f[F_BW + 1])
        return ch.sample()
