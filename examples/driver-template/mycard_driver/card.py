"""The card: the methods a lab fills in for its DAQ hardware.

:class:`Card` is the interface; each method says what the driver needs from it. A real card's
implementation calls the vendor's library (NI-DAQmx, Red Pitaya SCPI, a comedi device, ...).
:class:`FakeCard` implements it in software, a static tube with a sensor, so the driver passes
``scanctl driver check mycard`` and a job runs before the hardware is there.
"""

from __future__ import annotations

import time


class CardError(OSError):
    """The card failed or went away (the driver turns it into DriverFault)."""


class CardTimeout(CardError):
    """The card did not answer in time (the driver turns it into DriverTimeout)."""


class Card:
    """What the driver needs from a DAQ card: two analogue outputs, two inputs, a watchdog."""

    def open(self, rate_hz: float) -> None:
        """Connect, set the sample clock to ``rate_hz``, outputs at 0 V. Raise CardError if not."""
        raise NotImplementedError

    def min_period_s(self) -> float | None:
        """The shortest period the card (and its bus) serves reliably, s; ``None``: no limit."""
        raise NotImplementedError

    def arm_watchdog(self, timeout_s: float) -> None:
        """Have the card's own timer drive both outputs to 0 V when no write came for ``timeout_s``
        (the loop may die: the hardware must still come to rest)."""
        raise NotImplementedError

    def write_outputs(self, ux: float, uy: float) -> None:
        """Set both outputs (V, within range: the driver has clamped them). Feeds the watchdog."""
        raise NotImplementedError

    def read_inputs(self) -> tuple[float, float, float]:
        """The latest sample of both inputs (m, after the sensor's calibration) and the
        ``time.perf_counter()`` time it was taken at (convert the card's timestamp)."""
        raise NotImplementedError

    def read_outputs(self) -> tuple[float, float]:
        """What the outputs hold now, as the card reports it (a read-back, not the last write)."""
        raise NotImplementedError

    def close(self) -> None:
        """Outputs to 0 V, disconnect. Never raises."""
        raise NotImplementedError


class FakeCard(Card):
    """A card in software: a static tube (``gain_m_per_v`` metres per output volt) and its sensor.

    The watchdog acts when the outputs are next read (the fake's timer has no thread of its own);
    :meth:`unplug` makes it fail as a pulled cable would.
    """

    def __init__(self, gain_m_per_v: float = 1e-7):
        self.gain = gain_m_per_v
        self.is_open = self.unplugged = False
        self.held = (0.0, 0.0)
        self.watchdog_s: float | None = None
        self.t_write = time.monotonic()

    def _alive(self) -> None:
        if self.unplugged:
            raise CardError("fake card: unplugged")
        if not self.is_open:
            raise CardError("fake card: not open")

    def open(self, rate_hz: float) -> None:
        self.is_open, self.unplugged, self.held = True, False, (0.0, 0.0)
        self.t_write = time.monotonic()

    def min_period_s(self) -> float | None:
        return 1e-6  # a PCIe card's analogue update: about a microsecond

    def arm_watchdog(self, timeout_s: float) -> None:
        self.watchdog_s = timeout_s

    def _watchdog(self) -> None:
        if self.watchdog_s is not None and time.monotonic() - self.t_write > self.watchdog_s:
            self.held = (0.0, 0.0)

    def write_outputs(self, ux: float, uy: float) -> None:
        self._alive()
        self._watchdog()
        self.held, self.t_write = (ux, uy), time.monotonic()

    def read_inputs(self) -> tuple[float, float, float]:
        self._alive()
        self._watchdog()
        ux, uy = self.held
        return self.gain * ux, self.gain * uy, time.perf_counter()

    def read_outputs(self) -> tuple[float, float]:
        self._alive()
        self._watchdog()
        return self.held

    def close(self) -> None:
        self.held, self.is_open = (0.0, 0.0), False

    def unplug(self) -> None:
        self.unplugged = True
