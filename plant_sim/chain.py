"""The simulated plant chain, one tick at a time: DAC → amplifier → tube → sensor → ADC.

A DAC with ``dac.bits`` over ±limit, an amplifier of gain ``dac.amp_gain``, the tube (its
hysteresis and creep when the model has them, :mod:`plant_sim.hysteresis`, then the exact ZOH
update of every mode per period, :mod:`plant_sim.zoh`), a displacement sensor with seeded
Gaussian noise and an ADC with ``sensor.adc_bits`` over ±``sensor.adc_range_m``. The in-process
driver (:class:`drivers.sim.SimDriver`) and the SIL plant process (:mod:`plant_sim.sil.server`)
both run :class:`PlantChain`: one arithmetic, the same numbers.

Hysteresis sits on each axis channel's tube voltage (after the DAC and the amplifier; the driver
clamps to ±limit before). In twin-electrode drive the x electrodes get ``+u_x`` and ``−u_x``
and the bend follows the difference of their strains, ``(H[u_x] − H[−u_x]) / 2``. A PI operator
from the virgin state is odd, ``H[−u] = −H[u]`` (each play is: ``play_r[−u] = −play_r[u]`` for
``z(0) = 0``), so that difference is ``H[u_x]``: one operator per axis channel *is* one per
electrode, exactly. Only a drive imbalance (x+ at ``(1 + d) u_x``, x− at ``−(1 − d) u_x``)
breaks it: ``H`` is not homogeneous, and the per-channel operator misses a term of order
``d`` × the loop's nonlinearity (2 % × 12 % of the drive for ``tube-real``: a 0.2 % error of
the hysteresis itself, which it neglects). Creep follows the hysteresis and, being linear,
is folded into the modal update (:class:`ModalPlant`): no extra work per tick.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .exact_zoh import ExactModal
from .hysteresis import Creep
from .jit import csr, csr_matvec, njit
from .modal import ModalModel
from .schema import parse_section, real, setting, whole
from .zoh import discretize

__all__ = ["SensorSettings", "DacSettings", "parse_sensor", "parse_dac", "quantiser", "plant_step",
           "play_step", "Play", "ModalPlant", "LockstepError", "PlantChain"]


@dataclass(frozen=True)
class SensorSettings:
    """The scanner config's ``sensor`` section: the displacement sensor and its ADC."""

    noise_m: float = setting(0.0, real(lo=0.0), "RMS sensor noise per sample, m")
    adc_bits: int = setting(0, whole(0, 32), "ADC resolution; 0: no quantisation")
    adc_range_m: float = setting(50e-6, real(lo=0.0, lo_open=True), "ADC full scale is ±adc_range_m, m")
    seed: int = setting(0, whole(lo=0), "seed of the sensor noise")


@dataclass(frozen=True)
class DacSettings:
    """The scanner config's ``dac`` section: the DAC and the amplifier behind it."""

    bits: int = setting(0, whole(0, 32), "DAC resolution over ±limit_v; 0: no quantisation")
    amp_gain: float = setting(1.0, real(lo=0.0, lo_open=True), "tube volts per commanded volt")


def parse_sensor(raw: Any, field: str = "sensor") -> SensorSettings:
    """Sensor settings from a scanner config's ``sensor`` section (``None``: defaults)."""
    return parse_section(SensorSettings, raw, field)


def parse_dac(raw: Any, field: str = "dac") -> DacSettings:
    """DAC settings from a scanner config's ``dac`` section (``None``: defaults)."""
    return parse_section(DacSettings, raw, field)


def quantiser(bits: int, full_scale: float) -> float:
    """LSB of a bipolar converter with ``bits`` over ±full_scale (0: no quantisation)."""
    return 0.0 if bits <= 0 else 2.0 * full_scale / 2**bits


@njit
def plant_step(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, xu: np.ndarray, out: np.ndarray,
               ux: float, uy: float) -> tuple[float, float]:
    """One period of :class:`ModalPlant` (compiled): ``out = M [s; u]``, the state part copied back
    into ``xu``; returns the new output ``(w_x, w_y)``. ``M`` as :func:`plant_sim.jit.csr` gives it."""
    n2 = xu.size - 2
    xu[n2], xu[n2 + 1] = ux, uy
    csr_matvec(indptr, indices, data, xu, out)
    for i in range(n2):
        xu[i] = out[i]
    return out[n2], out[n2 + 1]


@njit
def adc_step(w: float, lsb: float, r: float) -> float:
    """The ADC of :meth:`PlantChain.sample`, compiled: ``min(max(round(w / lsb) * lsb, -r), r)``
    (``round`` is ``rint``: half to even), for the compiled loops."""
    q = np.rint(w / lsb) * lsb
    q = q if not (-r > q) else -r  # Python's max(q, -r)
    return q if not (r < q) else r  # min(., r)


@njit
def tube_step(conv: np.ndarray, hyst: tuple, ux: float, uy: float) -> tuple[float, float]:
    """:meth:`PlantChain.tube_input` for the compiled loops: the tube volts a command ``(ux, uy)``
    (V) becomes — DAC quantisation (``rint``: half to even, as ``round``), amplifier gain, the play
    operators (:func:`play_step`, which it moves). ``conv = [dac_lsb, adc_lsb, adc_range, amp_gain,
    limit_v]``; ``hyst = (there are play operators, hs_x, z_x, r_x, p_x, hs_y, z_y, r_y, p_y)``."""
    lsb, g = conv[0], conv[3]
    if lsb:
        ux, uy = np.rint(ux / lsb) * lsb, np.rint(uy / lsb) * lsb
    ux, uy = ux * g, uy * g
    if hyst[0]:
        ux = play_step(hyst[1], hyst[2], hyst[3], hyst[4], ux)
        uy = play_step(hyst[5], hyst[6], hyst[7], hyst[8], uy)
    return ux, uy


@njit
def play_step(hs: np.ndarray, z: np.ndarray, r: np.ndarray, p: np.ndarray, u: float) -> float:
    """One sample of :class:`plant_sim.hysteresis.PlayStack`, compiled, the same operations in the
    same order: ``hs = [p0, d, k, P, S, C, u_prev]``, ``z`` the plays, ``r``, ``p`` the thresholds
    and weights past the linear one."""
    d = hs[1]
    if (u - hs[6]) * d < 0.0:  # reversal: the tracking prefix freezes where the input turned
        k = int(hs[2])
        if k:
            uo = hs[6]
            for i in range(k):
                z[i] = uo - d * r[i]
            hs[5] += hs[3] * uo - d * hs[4]
            hs[3] = hs[4] = 0.0
            hs[2] = 0.0
        d = -d
        hs[1] = d
    k = int(hs[2])
    n = r.size
    if k < n and d * u > d * z[k] + r[k]:  # operators the input now carries along
        P, S, C = hs[3], hs[4], hs[5]
        while k < n and d * u > d * z[k] + r[k]:
            P += p[k]
            S += p[k] * r[k]
            C -= p[k] * z[k]
            k += 1
        hs[3], hs[4], hs[5], hs[2] = P, S, C, float(k)
    hs[6] = u
    return (hs[0] + hs[3]) * u - d * hs[4] + hs[5]


class Play:
    """:class:`plant_sim.hysteresis.PlayStack` on arrays, stepped by :func:`play_step` (what the
    plant chain and the compiled loop run)."""

    def __init__(self, thresholds_v: np.ndarray, weights: np.ndarray):
        self.r = np.ascontiguousarray(thresholds_v[1:], float)
        self.p = np.ascontiguousarray(weights[1:], float)
        self.z = np.zeros(self.r.size)
        self.hs = np.zeros(7)
        self.hs[0] = float(weights[0])
        self.reset()

    def reset(self) -> None:
        """The virgin state: every play at 0, input 0."""
        self.z[:] = 0.0
        self.hs[1:] = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def step(self, u: float) -> float:
        return play_step(self.hs, self.z, self.r, self.p, u)


class ModalPlant:
    """Exact ZOH update of a modal model, one period per :meth:`step`, allocation-free.

    State and input share one vector ``xu = [s; u]``; one product with
    ``M = [[A, B], [C A, C B]]`` gives the next state and the next output together, written
    into a second buffer (so input and output never alias) whose state part is copied back. The
    product runs compiled over ``M``'s nonzero entries (:func:`plant_step`): the modes are
    decoupled, so a state row has four or five of them. A model with residual static compliance
    ``D`` carries the held input in its state, ``s = [x; v; u_held]``, so ``w = C s`` includes
    ``D u_held`` and ``(A, B, C)`` stay the whole plant for the loop check.

    With ``creep``, its relaxations ``c`` (two per time constant) join the state,
    ``s = [x; v; (u_held;) c]``: the modes are driven by ``m = u + F c`` (``F`` the fractions)
    and ``c[n+1] = diag(a) c[n] + (1 − a) u[n]``, so ``A ← [[A, B F], [0, diag(a)]]`` and
    ``B ← [B; 1 − a]``: the same single product per tick.
    """

    def __init__(self, model: ModalModel, Ts: float, creep: Creep | None = None):
        d = discretize(model, Ts)
        n = d.n_modes
        # block form on the stacked state [x_1..x_n, v_1..v_n]
        A = np.zeros((2 * n, 2 * n))
        idx = np.arange(n)
        A[idx, idx], A[idx, n + idx] = d.Ad[:, 0, 0], d.Ad[:, 0, 1]
        A[n + idx, idx], A[n + idx, n + idx] = d.Ad[:, 1, 0], d.Ad[:, 1, 1]
        B = np.vstack([d.Bd[:, [0]] * d.b, d.Bd[:, [1]] * d.b])  # (2n, 2)
        C = np.hstack([d.c, np.zeros((2, n))])
        if np.any(d.d != 0):  # the held input as two more states, seen through D
            A = np.block([[A, np.zeros((2 * n, 2))], [np.zeros((2, 2 * n + 2))]])
            B = np.vstack([B, np.eye(2)])
            C = np.hstack([C, d.d])
        if creep is not None:
            J = creep.tau_s.size
            a = np.tile(creep.poles(Ts), 2)  # states [c_x1..c_xJ, c_y1..c_yJ]
            F = np.zeros((2, 2 * J))
            F[0, :J], F[1, J:] = creep.fraction[0], creep.fraction[1]
            G = np.kron(np.eye(2), np.ones((J, 1)))  # (2J, 2): each axis feeds its relaxations
            A = np.block([[A, B @ F], [np.zeros((2 * J, A.shape[1])), np.diag(a)]])
            B = np.vstack([B, G * (1.0 - a)[:, None]])
            C = np.hstack([C, np.zeros((2, 2 * J))])
        self.A, self.B, self.C = A, B, C
        self.M = np.block([[A, B], [C @ A, C @ B]])
        self.csr = csr(self.M)
        self.n2 = A.shape[0]
        self._buf = (np.zeros(self.n2 + 2), np.zeros(self.n2 + 2))  # [s; u] and the product's output
        self._cur = 0
        self.reset()

    def reset(self) -> None:
        for b in self._buf:
            b[:] = 0.0
        self.wx = self.wy = 0.0

    @property
    def s(self) -> np.ndarray:
        return self._buf[0][: self.n2]

    def step(self, ux: float, uy: float) -> None:
        self.wx, self.wy = plant_step(*self.csr, self._buf[0], self._buf[1], ux, uy)


class LockstepError(RuntimeError):
    """A lockstep read or write of a tick other than the one the plant is at."""


class PlantChain:
    """The plant side of one axis pair, one tick at a time: DAC → amplifier → tube → sensor → ADC.

    This is the arithmetic both the in-process :class:`SimDriver` and the SIL plant process
    (:mod:`plant_sim.sil.server`) run, so the two give the same numbers for the same model, period,
    seed and job length. Lockstep: :meth:`measure` of tick ``n`` is the output before ``u[n]``
    acts; :meth:`apply` of tick ``n`` holds ``u[n]`` for one period and moves to tick ``n + 1``.

    A model with ``hysteresis`` puts one :class:`Play` (a compiled
    :class:`plant_sim.hysteresis.PlayStack`) on each axis's
    tube voltage (module docstring); one with ``creep`` folds it into the modal update. Both
    start virgin at :meth:`reset` (as a tube after depoling would: no remanent state).

    Parameters
    ----------
    model : the plant's modal model (with its nonlinearity, if any).
    Ts : period (s).
    limit_v : DAC full scale, ±limit_v (V).
    sensor, dac : converter and noise settings; ``sensor.seed`` seeds the noise.
    """

    def __init__(self, model: ModalModel, Ts: float, limit_v: float,
                 sensor: SensorSettings = SensorSettings(), dac: DacSettings = DacSettings()):
        self.model = model
        self.limit_v = float(limit_v)
        self.sensor, self.dac = sensor, dac
        self._dac_lsb = quantiser(dac.bits, limit_v)
        self._adc_lsb = quantiser(sensor.adc_bits, sensor.adc_range_m)
        self._gain = dac.amp_gain
        self._range = sensor.adc_range_m
        self.set_period(Ts)
        self.reseed(sensor.seed)
        self.tick = 0

    def set_period(self, Ts: float) -> None:
        """Rediscretise the tube for period ``Ts`` (s) and reset its state."""
        self.Ts = float(Ts)
        self.plant = ModalPlant(self.model, self.Ts, self.model.creep)
        h = self.model.hysteresis
        self.hyst = None if h is None else tuple(Play(h.thresholds_v[a], h.weights[a]) for a in range(2))
        self.tick = 0

    def reseed(self, seed: int) -> None:
        """Restart the noise generator from ``seed``; no noise is drawn until :meth:`prepare`."""
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._set_noise(np.zeros((0, 2)))

    def _set_noise(self, noise: np.ndarray) -> None:
        """The drawn noise (ticks, 2): an array for the compiled loops, and a flat view of it whose
        items are Python floats for :meth:`sample` (no copy: a list of the draws would cost as
        much memory again as the job's table)."""
        self.noise = np.ascontiguousarray(noise, float)
        self._noise_flat = memoryview(self.noise.reshape(-1))

    def prepare(self, ticks: int) -> None:
        """Draw the sensor noise of ticks 0..ticks at once (continuing the generator)."""
        noise = (self._rng.standard_normal((ticks + 1, 2)) * self.sensor.noise_m
                 if self.sensor.noise_m > 0 else np.zeros((ticks + 1, 2)))
        self._set_noise(noise)

    def extend_noise(self, ticks: int) -> None:
        """Append noise for ``ticks`` more ticks (a free-running plant past the drawn ones)."""
        if self.sensor.noise_m > 0:
            more = self._rng.standard_normal((ticks, 2)) * self.sensor.noise_m
        else:
            more = np.zeros((ticks, 2))
        self._set_noise(np.concatenate([self.noise, more]))

    @property
    def noise_ticks(self) -> int:
        return self.noise.shape[0]

    def reset(self) -> None:
        """Tube at rest, tick 0, hysteresis virgin (the drawn noise stays)."""
        self.plant.reset()
        if self.hyst is not None:
            for h in self.hyst:
                h.reset()
        self.tick = 0

    def measure(self, tick: int) -> tuple[float, float]:
        """ADC reading (m) at ``tick``, which must be the plant's current tick."""
        if tick != self.tick:
            raise LockstepError(f"lockstep: read of tick {tick}, plant is at tick {self.tick}")
        return self.sample()

    def sample(self) -> tuple[float, float]:
        """ADC reading (m) now: tube output, plus the noise of this tick if drawn, quantised."""
        wx, wy = self.plant.wx, self.plant.wy
        tick = self.tick
        if tick < self.noise.shape[0]:
            nf = self._noise_flat
            wx, wy = wx + nf[2 * tick], wy + nf[2 * tick + 1]
        lsb = self._adc_lsb
        if lsb:
            r = self._range
            wx = min(max(round(wx / lsb) * lsb, -r), r)
            wy = min(max(round(wy / lsb) * lsb, -r), r)
        return wx, wy

    def apply(self, tick: int, ux: float, uy: float) -> None:
        """Hold ``(ux, uy)`` (V, within the limit) for the period of ``tick``, the current tick."""
        if tick != self.tick:
            raise LockstepError(f"lockstep: write of tick {tick}, plant is at tick {self.tick}")
        self.advance(ux, uy)

    def advance(self, ux: float, uy: float) -> None:
        """One period with ``(ux, uy)`` (V) held: DAC quantisation, amplifier, hysteresis, exact
        ZOH step (creep in it)."""
        self.plant.step(*self.tube_input(ux, uy))
        self.tick += 1

    # ----- the wall clock: the tube between the real times commands arrive at ---------------------

    _edge0: float | None = None  # the sample clock's t0 (:meth:`sample_clock`); None: none

    def start_clock(self, t: float) -> None:
        """Follow a clock from now (``t``, s) on: :meth:`measure_at` and :meth:`apply_at` move the tube
        over the real intervals between them (exact ZOH over each, :mod:`plant_sim.exact_zoh`)
        instead of one period per :meth:`apply`. The tube is at rest holding 0 V."""
        self._exact = ExactModal.from_model(self.model)
        self._t = float(t)
        self._held = (0.0, 0.0)
        self._edge0 = None

    def sample_clock(self, t0: float) -> None:
        """Sample on a clock from ``t0`` (s) on, as a hardware-timed converter does: the reading of
        ``tick`` is the tube at ``t0 + tick Ts`` whenever :meth:`measure_at` is called (the
        converter holds it when the previous command arrived after that edge). Without it a
        reading is the tube at the time :meth:`measure_at` is given."""
        self._edge0 = float(t0)
        self._latch = self._exact.output(self.plant.s)

    def _edge(self, tick: int) -> float | None:
        """Latch the sample of ``tick``'s clock edge if the tube has not passed it yet; its time."""
        tb = self._edge0 + tick * self.Ts
        if tb > self._t:
            self._catch_up(tb)
            self._latch = (self.plant.wx, self.plant.wy)
            return tb
        return None

    def _catch_up(self, t: float) -> None:
        """Move the tube to time ``t`` with the held tube voltage (a time before the last one: none)."""
        dt = t - self._t
        if dt > 0.0:
            self._exact.advance(self.plant.s, dt, *self._held)
            self._t = t
        self.plant.wx, self.plant.wy = self._exact.output(self.plant.s)

    def measure_at(self, tick: int, t: float) -> tuple[float, float]:
        """ADC reading (m) of ``tick`` read at time ``t`` (s): the tube as it is then, or with a
        :meth:`sample_clock`, as it was at the tick's edge."""
        if tick != self.tick:
            raise LockstepError(f"lockstep: read of tick {tick}, plant is at tick {self.tick}")
        if self._edge0 is None:
            self._catch_up(t)
            return self.sample()
        self._edge(tick)
        self.plant.wx, self.plant.wy = self._latch
        return self.sample()

    def apply_at(self, tick: int, t: float, ux: float, uy: float) -> None:
        """The command of ``tick`` arrives at time ``t`` (s): the tube moves to ``t`` with the one held
        before, then holds ``(ux, uy)`` (DAC, amplifier, hysteresis) from ``t`` until the next."""
        if tick != self.tick:
            raise LockstepError(f"lockstep: write of tick {tick}, plant is at tick {self.tick}")
        if self._edge0 is not None and t > self._edge0 + (tick + 1) * self.Ts:
            self._edge(tick + 1)  # this command is a period late: the next tick's sample is taken first
        self._catch_up(t)
        self._held = self.tube_input(ux, uy)
        self.tick += 1

    def tube_input(self, ux: float, uy: float) -> tuple[float, float]:
        """The tube volts a command ``(ux, uy)`` (V) becomes: DAC, amplifier, hysteresis (which it moves)."""
        lsb = self._dac_lsb
        if lsb:
            ux, uy = round(ux / lsb) * lsb, round(uy / lsb) * lsb
        g = self._gain
        h = self.hyst
        if h is None:
            return ux * g, uy * g
        return h[0].step(ux * g), h[1].step(uy * g)
