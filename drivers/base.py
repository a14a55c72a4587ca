"""The driver interface every backend implements (in-process plant, Zenoh SIL, hardware).

Like ros2_control's hardware interface: the controller only sees ``read`` (two measured
displacements) and ``write`` (two output voltages), once per period. The driver is the last
line of defence: it never lets a voltage beyond the configured range through and counts every
clamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DriverError", "DriverTimeout", "DriverFault", "DriverLimit", "Channel", "ChannelInfo",
           "Driver"]


class DriverError(RuntimeError):
    """Base class of driver errors."""


class DriverTimeout(DriverError):
    """The backend did not answer in time."""


class DriverFault(DriverError):
    """The backend is lost or reports a fault (plant died, bad reply)."""


class DriverLimit(DriverError):
    """A command was not a finite number (a clamp is counted, not raised)."""


@dataclass(frozen=True)
class Channel:
    """One channel of a driver: its name, unit, symmetric range and calibration."""

    name: str
    unit: str
    limit: float  # symmetric range ±limit in `unit`
    calibration: float = 1.0  # physical units per raw unit (e.g. V at the tube per DAC volt)


@dataclass(frozen=True)
class ChannelInfo:
    """What a driver drives and measures: the loop checks it against the scanner when armed."""

    outputs: tuple[Channel, Channel]  # u_x, u_y
    inputs: tuple[Channel, Channel]  # w_x, w_y

    def mismatch(self, limit_v: float, amp_gain: float) -> tuple[str, str] | None:
        """``(field, reason)`` where the channels disagree with the scanner, else ``None``.

        Parameters
        ----------
        limit_v : the scanner's ``amplifier.limit_v`` (V).
        amp_gain : the scanner's ``dac.amp_gain`` (tube volts per commanded volt).
        """
        for ch in self.outputs:
            if ch.unit != "V":
                return "backend", f"output {ch.name} is in {ch.unit!r}, the loop commands V"
            if abs(ch.limit - limit_v) > 1e-9 * limit_v:
                return "amplifier.limit_v", (f"{limit_v:g} V, but the driver's {ch.name} range is "
                                             f"±{ch.limit:g} V")
            if abs(ch.calibration - amp_gain) > 1e-9 * amp_gain:
                return "dac.amp_gain", (f"{amp_gain:g}, but the driver's {ch.name} has "
                                        f"{ch.calibration:g} tube volts per volt")
        for ch in self.inputs:
            if ch.unit != "m":
                return "backend", f"input {ch.name} is in {ch.unit!r}, the loop tracks m"
        return None


class Driver:
    """Base of all backends: ``open`` / ``close`` (context manager), ``read`` / ``write``.

    ``read(tick)`` returns the measured displacements (m) at tick ``tick``; ``write(tick, ux,
    uy)`` commands the voltages held from that tick to the next. Subclasses implement
    ``read`` and ``_write``; :meth:`write` clamps, counts clamps and rejects non-finite values
    before anything reaches ``_write``.
    """

    info: ChannelInfo
    # the shortest period this backend has shown it can serve in real time (s), measured when it
    # opened; None: no limit measured (an in-process plant answers within the tick)
    min_period_s: float | None = None
    # the time.perf_counter() time (CLOCK_MONOTONIC) at which the measurement the last read()
    # returned was taken; None: this driver does not stamp its samples (the loop cannot check
    # their age). In real time the loop faults on a measurement older than loop.max_sample_age_s.
    sample_time_s: float | None = None
    # real time, a backend whose converter runs on a clock of its own (a plant process, a card's
    # sample clock): the time.perf_counter() time of its tick-0 edge, set when it opened; the loop
    # puts its deadlines just after those edges (not at a random phase to them, which would add up
    # to a period of delay). None: it samples when read (or on the loop's clock, sample_clock()).
    sample_clock_t0_s: float | None = None

    def __init__(self, limit_v: float):
        self.limit_v = float(limit_v)
        self.clamps = 0
        self.last_command = (0.0, 0.0)
        self.is_open = False

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def prepare(self, ticks: int) -> None:
        """Get ready for a job of ``ticks`` ticks, before :meth:`open` (e.g. draw its sensor noise
        at once, so nothing is allocated per tick). The default does nothing."""

    def wall_clock(self, on: bool) -> None:
        """The loop runs on the wall clock (``on``) or in lockstep; called before :meth:`open`. A
        simulated plant follows the clock it is told; hardware and a plant process have their own
        (the default does nothing)."""

    def open(self) -> None:
        """Connect to the backend; the outputs are at 0 V until the first :meth:`write`."""
        self.is_open = True

    def close(self) -> None:
        """Disconnect; the backend holds (or its watchdog drives to) 0 V."""
        self.is_open = False

    def read(self, tick: int) -> tuple[float, float]:  # pragma: no cover - interface
        """Measured (w_x, w_y) in m at ``tick``."""
        raise NotImplementedError

    def write(self, tick: int, ux: float, uy: float) -> tuple[float, float]:
        """Clamp to ±limit, count clamps, send; returns the voltages actually sent."""
        if not (math.isfinite(ux) and math.isfinite(uy)):
            raise DriverLimit(f"non-finite command ({ux}, {uy}) at tick {tick}")
        lim = self.limit_v
        if ux > lim or ux < -lim:
            ux = lim if ux > 0 else -lim
            self.clamps += 1
        if uy > lim or uy < -lim:
            uy = lim if uy > 0 else -lim
            self.clamps += 1
        self._write(tick, ux, uy)
        self.last_command = (ux, uy)
        return ux, uy

    def _write(self, tick: int, ux: float, uy: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError
