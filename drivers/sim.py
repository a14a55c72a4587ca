"""In-process plant: the simulated plant chain behind the driver interface.

The plant (e.g. the test model) sits behind the same interface as hardware; the arithmetic is
:class:`plant_sim.chain.PlantChain`, which the SIL plant process runs too, so the in-process and
the Zenoh backend give the same numbers.
"""

from __future__ import annotations

from plant_sim.chain import DacSettings, LockstepError, PlantChain, SensorSettings
from plant_sim.modal import ModalModel

from .base import Channel, ChannelInfo, Driver, DriverFault

__all__ = ["SimDriver"]


class SimDriver(Driver):
    """The in-process plant behind the driver interface (lockstep: one period per write)."""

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

    def open(self) -> None:
        super().open()
        self.chain.reset()

    def read(self, tick: int) -> tuple[float, float]:
        try:
            return self.chain.measure(tick)
        except LockstepError as exc:
            raise DriverFault(str(exc)) from None

    def _write(self, tick: int, ux: float, uy: float) -> None:
        try:
            self.chain.apply(tick, ux, uy)
        except LockstepError as exc:
            raise DriverFault(str(exc)) from None
