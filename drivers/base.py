"""The driver interface every backend implements (in-process plant, Zenoh SIL, hardware).

Like ros2_control's hardware interface: the controller only sees ``read`` (two measured
displacements) and ``write`` (two output voltages), once per period. The driver is the last
line of defence: it never lets a voltage beyond the configured range through and counts every
clamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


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
    name: str
    unit: str
    limit: float  # symmetric range ±limit in `unit`
    calibration: float = 1.0  # physical units per raw unit (e.g. V at the tube per DAC volt)


@dataclass(frozen=True)
class ChannelInfo:
    outputs: tuple[Channel, Channel]  # u_x, u_y
    inputs: tuple[Channel, Channel]  # w_x, w_y


class Driver:
    """Base of all backends: ``open`` / ``close`` (context manager), ``read`` / ``write``.

    ``read(tick)`` returns the measured displacements (m) at tick ``tick``; ``write(tick, ux,
    uy)`` commands the voltages held from that tick to the next. Subclasses implement
    ``read`` and ``_write``; :meth:`write` clamps, counts clamps and rejects non-finite values
    before anything reaches ``_write``.
    """

    info: ChannelInfo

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

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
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
