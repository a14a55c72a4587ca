"""In-process plant: a modal model simulated exactly under zero-order hold.

The plant (e.g. the test model) sits behind the same interface as hardware: a DAC with
``dac_bits`` over ±limit, an amplifier of gain ``amp_gain``, the tube (exact ZOH update of
every mode per period, :mod:`plant_sim.zoh`), a displacement sensor with seeded Gaussian noise
and an ADC with ``adc_bits`` over ±``adc_range_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim.modal import ModalModel
from plant_sim.zoh import discretize

from .base import Channel, ChannelInfo, Driver, DriverError


@dataclass(frozen=True)
class SensorSettings:
    noise_m: float = 0.0  # RMS sensor noise per sample
    adc_bits: int = 0  # 0: no quantisation
    adc_range_m: float = 50e-6  # ADC full scale is ±adc_range_m
    seed: int = 0


@dataclass(frozen=True)
class DacSettings:
    bits: int = 0  # 0: no quantisation
    amp_gain: float = 1.0  # tube volts per commanded volt


def quantiser(bits: int, full_scale: float) -> float:
    """LSB of a bipolar converter with ``bits`` over ±full_scale (0: no quantisation)."""
    return 0.0 if bits <= 0 else 2.0 * full_scale / 2**bits


class ModalPlant:
    """Exact ZOH update of a modal model, one period per :meth:`step`, allocation-free.

    State and input share one vector ``xu = [s; u]``; one product with
    ``M = [[A, B], [C A, C B]]`` gives the next state and the next output together, written
    into the other of two buffers (so input and output never alias), which then becomes the
    current one.
    """

    def __init__(self, model: ModalModel, Ts: float):
        d = discretize(model, Ts)
        n = d.n_modes
        # block form on the stacked state [x_1..x_n, v_1..v_n]
        A = np.zeros((2 * n, 2 * n))
        idx = np.arange(n)
        A[idx, idx], A[idx, n + idx] = d.Ad[:, 0, 0], d.Ad[:, 0, 1]
        A[n + idx, idx], A[n + idx, n + idx] = d.Ad[:, 1, 0], d.Ad[:, 1, 1]
        B = np.vstack([d.Bd[:, [0]] * d.b, d.Bd[:, [1]] * d.b])  # (2n, 2)
        C = np.hstack([d.c, np.zeros((2, n))])
        self.A, self.B, self.C = A, B, C
        self.M = np.block([[A, B], [C @ A, C @ B]])
        self.n2 = 2 * n
        self._buf = (np.zeros(2 * n + 2), np.zeros(2 * n + 2))
        self._mv = tuple(memoryview(b) for b in self._buf)
        self.reset()

    def reset(self) -> None:
        for b in self._buf:
            b[:] = 0.0
        self._cur = 0
        self.wx = self.wy = 0.0

    @property
    def s(self) -> np.ndarray:
        return self._buf[self._cur][: self.n2]

    def step(self, ux: float, uy: float) -> None:
        cur, nxt = self._cur, 1 - self._cur
        mv = self._mv[cur]
        mv[self.n2], mv[self.n2 + 1] = ux, uy
        np.dot(self.M, self._buf[cur], out=self._buf[nxt])
        out = self._mv[nxt]
        self.wx, self.wy = out[self.n2], out[self.n2 + 1]
        self._cur = nxt


class SimDriver(Driver):
    """The in-process plant behind the driver interface (lockstep: one period per write)."""

    def __init__(self, plant: ModalModel, Ts: float, limit_v: float,
                 sensor: SensorSettings = SensorSettings(), dac: DacSettings = DacSettings()):
        super().__init__(limit_v)
        self.Ts = float(Ts)
        self.plant = ModalPlant(plant, Ts)
        self.sensor, self.dac = sensor, dac
        self._dac_lsb = quantiser(dac.bits, limit_v)
        self._adc_lsb = quantiser(sensor.adc_bits, sensor.adc_range_m)
        self._rng = np.random.default_rng(sensor.seed)
        self._noise = np.zeros((0, 2))
        self._noise_list: list = []
        self._tick = 0
        self.info = ChannelInfo(
            outputs=(Channel("u_x", "V", limit_v, dac.amp_gain), Channel("u_y", "V", limit_v, dac.amp_gain)),
            inputs=(Channel("w_x", "m", sensor.adc_range_m), Channel("w_y", "m", sensor.adc_range_m)),
        )

    def prepare(self, ticks: int) -> None:
        """Draw the sensor noise for a whole job at once (seeded, no per-tick allocation)."""
        self._noise = (self._rng.standard_normal((ticks + 1, 2)) * self.sensor.noise_m
                       if self.sensor.noise_m > 0 else np.zeros((ticks + 1, 2)))
        self._noise_list = self._noise.tolist()

    def open(self) -> None:
        super().open()
        self.plant.reset()
        self._tick = 0

    def read(self, tick: int) -> tuple[float, float]:
        if tick != self._tick:
            raise DriverError(f"lockstep: read of tick {tick}, plant is at tick {self._tick}")
        wx, wy = self.plant.wx, self.plant.wy
        if tick < len(self._noise_list):
            nx, ny = self._noise_list[tick]
            wx, wy = wx + nx, wy + ny
        lsb = self._adc_lsb
        if lsb:
            r = self.sensor.adc_range_m
            wx = min(max(round(wx / lsb) * lsb, -r), r)
            wy = min(max(round(wy / lsb) * lsb, -r), r)
        return wx, wy

    def _write(self, tick: int, ux: float, uy: float) -> None:
        if tick != self._tick:
            raise DriverError(f"lockstep: write of tick {tick}, plant is at tick {self._tick}")
        lsb = self._dac_lsb
        if lsb:
            ux, uy = round(ux / lsb) * lsb, round(uy / lsb) * lsb
        g = self.dac.amp_gain
        self.plant.step(ux * g, uy * g)
        self._tick += 1
