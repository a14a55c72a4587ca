"""A scanctl driver kind for a DAQ card (``backend.kind: mycard``).

Three parts, each in its own module:

- :mod:`mycard_driver.card`: the card itself, the only code that talks to the hardware. Fill in
  :class:`~mycard_driver.card.Card` for yours; :class:`~mycard_driver.card.FakeCard` stands in
  for it until then (and in your tests).
- :mod:`mycard_driver.driver`: the driver interface the loop calls (``read``/``write``, once per
  period), on top of a card. You should not need to change it.
- :data:`KIND` (here): what scanctl finds through the entry point, with the settings the scanner
  file gives under ``backend.mycard:``.
"""

from __future__ import annotations

from drivers.registry import DriverKind

from .driver import CardDriver, MyCardSettings

__all__ = ["KIND", "CardDriver", "MyCardSettings"]

KIND = DriverKind(
    build=CardDriver,
    summary="template DAQ card driver (the fake card until card.py is filled in)",
    settings=MyCardSettings,
    lose=lambda drv: drv.card.unplug(),  # driver check only: the card goes away mid-run
)
