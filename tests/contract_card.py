"""A fake DAQ card behind the driver interface, for the contract's tests: it keeps every rule of
:mod:`drivers.contract`, unless ``backend.card.breaks`` names one it breaks on purpose (each a
mistake a driver for a real card could make).

The card: two outputs held between writes (a first-order amplifier to a static tube,
``w = 0.1 µm/V``), a watchdog timer that zeroes the outputs ``watchdog_s`` after the last write
(evaluated when the outputs are read back, as the card's own timer would have acted), a declared
shortest period of 1 µs, samples stamped with ``time.perf_counter()``, and a plug that ``lose``
pulls.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass

from drivers.base import Channel, ChannelInfo, Driver, DriverFault
from drivers.registry import DriverContext, DriverKind
from plant_sim.schema import one_of, real, setting

BREAKS = ("", "channels", "clamp", "slew", "non_finite", "stops", "fault_class", "sigint", "watchdog",
          "min_period", "stale", "errors")
GAIN_M_PER_V = 1e-7


@dataclass(frozen=True)
class CardSettings:
    """The ``backend.card`` section of the fake card."""

    breaks: str = setting("", one_of(*BREAKS), "the rule this card breaks on purpose ('': none)")
    watchdog_s: float = setting(0.02, real(1e-3, 10.0), "outputs to 0 V this long after the last write, s")


class CardDriver(Driver):
    def __init__(self, ctx: DriverContext):
        super().__init__(ctx.limit_v)
        self.ctx, self.opts = ctx, ctx.settings or CardSettings()
        self.breaks = self.opts.breaks
        lim = ctx.limit_v * (2.0 if self.breaks == "channels" else 1.0)
        self.info = ChannelInfo(
            outputs=(Channel("u_x", "V", lim, ctx.amp_gain), Channel("u_y", "V", lim, ctx.amp_gain)),
            inputs=(Channel("w_x", "m", ctx.adc_range_m), Channel("w_y", "m", ctx.adc_range_m)))
        self.watchdog_s = self.opts.watchdog_s
        self.sample_time_s: float | None = None
        if self.breaks == "slew":
            self.slew_v_per_s = ctx.slew_v_per_s / 100  # declared, never applied
        self.unplugged = False

    def open(self) -> None:
        super().open()
        self.held, self.w, self.tick = (0.0, 0.0), (0.0, 0.0), 0
        self.t_write = time.monotonic()
        self.min_period_s = -1.0 if self.breaks == "min_period" else 1e-6
        self.sample_time_s = time.perf_counter() if self.breaks == "stale" else None

    def read(self, tick: int) -> tuple[float, float]:
        if self.unplugged:
            if self.breaks == "errors":
                raise OSError("card: device unplugged")
            raise DriverFault("card: device unplugged")
        if self.ctx.clock == "lockstep" and tick != self.tick:
            raise DriverFault(f"card: read of tick {tick} at tick {self.tick}")
        if self.breaks == "sigint" and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a vendor library that ignores Ctrl-C
        if self.breaks != "stale":
            self.sample_time_s = time.perf_counter()
        return self.w

    def write(self, tick: int, ux: float, uy: float) -> tuple[float, float]:
        if self.breaks == "non_finite" and not (math.isfinite(ux) and math.isfinite(uy)):
            ux, uy = 0.0, 0.0  # "safe" zero instead of refusing: the loop never learns
        if self.breaks == "fault_class" and not (math.isfinite(ux) and math.isfinite(uy)):
            raise DriverFault(f"card: bad command ({ux}, {uy})")
        before, clamps = self.last_command, self.clamps
        sent = super().write(tick, ux, uy)
        if self.breaks == "clamp":
            self.clamps = clamps
        if self.breaks == "stops":
            self.last_command = before  # kept in a register the driver never updates
        return sent

    def _write(self, tick: int, ux: float, uy: float) -> None:
        if self.unplugged:
            if self.breaks == "errors":
                raise OSError("card: device unplugged")
            raise DriverFault("card: unplugged")
        self.held, self.t_write, self.tick = (ux, uy), time.monotonic(), tick + 1
        self.w = (GAIN_M_PER_V * ux, GAIN_M_PER_V * uy)

    def output_v(self) -> tuple[float, float]:
        if self.breaks != "watchdog" and time.monotonic() - self.t_write > self.watchdog_s:
            return (0.0, 0.0)
        return self.held

    def close(self) -> None:
        if self.breaks == "sigint" and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.default_int_handler)
        super().close()


def _lose(drv: CardDriver) -> None:
    drv.unplugged = True


KIND = DriverKind(CardDriver, "a fake DAQ card for the contract's tests", CardSettings, lose=_lose)
