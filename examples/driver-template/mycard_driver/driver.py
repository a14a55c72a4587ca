"""The driver interface on top of a :class:`~mycard_driver.card.Card`.

The base class (:class:`drivers.base.Driver`) already refuses non-finite commands
(``DriverLimit``), clamps at ±limit and counts the clamps; this class adds what the contract asks
of a real card: the channels the scanner must agree with, the declared shortest period, the
watchdog, stamped samples, and the card's errors as ``DriverFault`` / ``DriverTimeout``.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.base import Channel, ChannelInfo, Driver, DriverFault, DriverTimeout
from drivers.registry import DriverContext
from plant_sim.schema import one_of, real, setting

from .card import Card, CardError, CardTimeout, FakeCard


@dataclass(frozen=True)
class MyCardSettings:
    """The ``backend.mycard`` section of a scanner file."""

    card: str = setting("fake", one_of("fake"), "which card: fake (add yours, e.g. 'pcie-6363')")
    watchdog_s: float = setting(0.05, real(1e-3, 10.0), "outputs to 0 V this long after the last write, s")
    gain_m_per_v: float = setting(1e-7, real(lo=0.0, lo_open=True), "fake card: metres per output volt")


def make_card(settings: MyCardSettings) -> Card:
    """The card the settings name (add a branch for yours)."""
    return FakeCard(settings.gain_m_per_v)


class CardDriver(Driver):
    """A DAQ card behind the driver interface (``read``/``write`` once per period)."""

    def __init__(self, ctx: DriverContext):
        super().__init__(ctx.limit_v)
        self.settings = ctx.settings or MyCardSettings()
        self.Ts = ctx.Ts
        self.card = make_card(self.settings)
        self.watchdog_s = self.settings.watchdog_s
        self.sample_time_s: float | None = None
        self.next_tick = 0
        # the card's outputs reach the tube through the amplifier (its gain), its inputs are the
        # sensor's metres: the loop checks both against the scanner file when it arms
        self.info = ChannelInfo(
            outputs=(Channel("ao0", "V", ctx.limit_v, ctx.amp_gain),
                     Channel("ao1", "V", ctx.limit_v, ctx.amp_gain)),
            inputs=(Channel("ai0", "m", ctx.adc_range_m), Channel("ai1", "m", ctx.adc_range_m)))

    def _card(self, what: str, fn, *args):
        """Call the card; its errors become the errors the loop handles (fault → ramp or zero)."""
        try:
            return fn(*args)
        except CardTimeout as exc:
            raise DriverTimeout(f"mycard: {what}: {exc}") from None
        except CardError as exc:
            raise DriverFault(f"mycard: {what}: {exc}") from None

    def open(self) -> None:
        self._card("open", self.card.open, 1.0 / self.Ts)
        self._card("watchdog", self.card.arm_watchdog, self.watchdog_s)
        self.min_period_s = self._card("min_period", self.card.min_period_s)
        self.next_tick = 0
        super().open()

    def close(self) -> None:
        self.card.close()
        super().close()

    def read(self, tick: int) -> tuple[float, float]:
        if tick != self.next_tick:  # the loop and the card disagree on the time: stop
            raise DriverFault(f"mycard: read of tick {tick}, the card is at tick {self.next_tick}")
        wx, wy, t = self._card(f"read at tick {tick}", self.card.read_inputs)
        self.sample_time_s = t
        return wx, wy

    def _write(self, tick: int, ux: float, uy: float) -> None:
        self._card(f"write at tick {tick}", self.card.write_outputs, ux, uy)
        self.next_tick = tick + 1

    def output_v(self) -> tuple[float, float]:
        """What the card's outputs hold now (its read-back): ``driver check`` sees the watchdog act."""
        return self._card("read-back", self.card.read_outputs)
