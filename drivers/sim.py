"""In-process plant: the simulated plant chain behind the driver interface.

The plant (e.g. the test model) sits behind the same interface as hardware; the arithmetic is
:class:`plant_sim.chain.PlantChain`, which the SIL plant process runs too, so the in-process and
the Zenoh backend give the same numbers.
"""

from __future__ import annotations

import time

from plant_sim.chain import DacSettings, LockstepError, PlantChain, SensorSettings
from plant_sim.modal import ModalModel

from .base import Channel, ChannelInfo, Driver, DriverFault

__all__ = ["SimDriver"]


class SimDriver(Driver):
    """The in-process plant behind the driver interface.

    Lockstep: one period per write. Real time (:meth:`wall_clock`, which the loop calls when its
    clock is ``realtime``): the tube follows the wall clock, each command acting from when it
    arrived for as long as it was held (exact ZOH over the real intervals,
    :meth:`plant_sim.chain.PlantChain.apply_at`), and every measurement is stamped
    (``sample_time_s``). The converter samples on the loop's clock (:meth:`sample_clock`): tick
    ``n`` reads the tube as it was at its deadline. A late loop then costs accuracy, as it would
    on hardware.
    """

    clock = staticmethod(time.perf_counter)  # the wall clock (a test may give its own)

    def __init__(self, plant: ModalModel, Ts: float, limit_v: float,
                 sensor: SensorSettings | None = None, dac: DacSettings | None = None):
        super().__init__(limit_v)
        sensor, dac = sensor or SensorSettings(), dac or DacSettings()
        self.Ts = float(Ts)
        self.chain = PlantChain(plant, Ts, limit_v, sensor, dac)
        self.plant = self.chain.plant
        self.sensor, self.dac = sensor, dac
        self.info = ChannelInfo(
            outputs=(Channel("u_x", "V", limit_v, dac.amp_gain), Channel("u_y", "V", limit_v, dac.amp_gain)),
            inputs=(Channel("w_x", "m", sensor.adc_range_m), Channel("w_y", "m", sensor.adc_range_m)),
        )

    def prepare(self, ticks: int) -> None:
        """Draw the sensor noise for a whole job at once (seeded, no per-tick allocation)."""
        self.chain.prepare(ticks)

    realtime = False

    def wall_clock(self, on: bool) -> None:
        self.realtime = bool(on)

    def open(self) -> None:
        super().open()
        self.chain.reset()
        if self.realtime:
            self.chain.start_clock(self.clock())

    def sample_clock(self, t0: float) -> None:
        """Real time: sample on the loop's clock from ``t0`` on (:meth:`PlantChain.sample_clock`), as a
        DAQ card's converter clocked by the loop's period does; the loop calls it when it starts."""
        if self.realtime:
            self.chain.sample_clock(t0)

    def read(self, tick: int) -> tuple[float, float]:
        try:
            if not self.realtime:
                return self.chain.measure(tick)
            t = self.clock()
            w = self.chain.measure_at(tick, t)
            c = self.chain
            self.sample_time_s = t if c._edge0 is None else c._edge0 + tick * self.Ts
            return w
        except LockstepError as exc:
            raise DriverFault(str(exc)) from None

    def _write(self, tick: int, ux: float, uy: float) -> None:
        try:
            if self.realtime:
                self.chain.apply_at(tick, self.clock(), ux, uy)
            else:
                self.chain.apply(tick, ux, uy)
        except LockstepError as exc:
            raise DriverFault(str(exc)) from None
