"""Drivers as plug-ins: a driver kind is an entry point of the group ``scanctl.drivers``.

A package that drives a lab's hardware registers its kind in its own ``pyproject.toml``::

    [project.entry-points."scanctl.drivers"]
    mycard = "mycard_driver:KIND"

where ``KIND`` is a :class:`DriverKind`: how to build the driver for a run (from a
:class:`DriverContext`), a one-line summary, and the settings it reads from the scanner's
``backend.<name>:`` section (a section dataclass declared with :func:`plant_sim.schema.setting`,
so a bad value fails naming ``backend.<name>.<key>``). The project's own backends (``sim``,
``zenoh``) register the same way. ``scanctl drivers`` lists what is installed, and
``scanctl driver check <name>`` runs the driver contract (:mod:`drivers.contract`) against it.

This module only finds and describes kinds; it imports nothing of the controller, so a driver
package depends on ``drivers`` alone.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any

from plant_sim.schema import ConfigError, parse_section

from .base import Driver

__all__ = ["GROUP", "KIND_PATTERN", "DriverContext", "DriverKind", "Installed", "installed", "kind",
           "kind_names", "parse_kind_settings"]

GROUP = "scanctl.drivers"
KIND_PATTERN = r"[a-z][a-z0-9_]*"


@dataclass(frozen=True)
class DriverContext:
    """What a run gives a driver kind to build its driver from (SI units).

    ``limit_v`` is the commanded range (``amplifier.limit_v / dac.amp_gain``): the driver clamps
    at ±``limit_v``; ``amp_gain`` tube volts per commanded volt; ``slew_v_per_s`` the amplifier's
    slew at the tube; ``adc_range_m`` the sensor's full scale; ``clock`` ``lockstep`` or
    ``realtime``; ``seed`` the sensor noise seed of this frame; ``settings`` the parsed
    ``backend.<name>`` section (``None`` for a kind without settings); ``scanner_path`` the
    scanner file (relative paths in the settings are relative to its folder); ``setup`` the run's
    whole setup (the project's own backends read the plant model from it; a hardware driver has
    no use for it).
    """

    Ts: float
    limit_v: float
    amp_gain: float
    slew_v_per_s: float
    adc_range_m: float
    clock: str
    seed: int = 0
    settings: Any = None
    scanner_path: Path | None = None
    setup: Any = None


@dataclass(frozen=True)
class DriverKind:
    """One installed kind of driver.

    Parameters
    ----------
    build : ``build(context) -> Driver``, a fresh, not yet opened driver for one run (or frame).
    summary : one line for ``scanctl drivers``.
    settings : the section dataclass of ``backend.<name>:`` (fields declared with
        :func:`plant_sim.schema.setting`), or ``None``: the kind takes no settings.
    output_v : optional read-back ``output_v(driver) -> (ux, uy)``: the voltages the backend's
        outputs hold now, as the backend itself reports them (``driver check`` uses it for the
        watchdog; a driver may instead have an ``output_v()`` method).
    watchdog_s : optional ``watchdog_s(driver)`` of an open driver: the seconds without a command
        after which the backend drives 0 V (a driver may instead have a ``watchdog_s`` attribute;
        ``None``: no watchdog).
    lose : optional test hook ``lose(driver)``: the backend goes away (the card is unplugged,
        the plant process killed); ``driver check`` then expects :class:`drivers.base.DriverFault`
        or :class:`drivers.base.DriverTimeout`, never another exception.
    """

    build: Callable[[DriverContext], Driver]
    summary: str = ""
    settings: type | None = None
    output_v: Callable[[Driver], tuple[float, float]] | None = None
    watchdog_s: Callable[[Driver], float | None] | None = None
    lose: Callable[[Driver], None] | None = None


@dataclass(frozen=True)
class Installed:
    """An installed kind as ``scanctl drivers`` lists it (the kind itself loads on demand)."""

    name: str
    package: str | None
    version: str | None
    entry_point: EntryPoint

    def load(self) -> DriverKind:
        """The :class:`DriverKind` (an entry point may also name a function returning one)."""
        obj = self.entry_point.load()
        if not isinstance(obj, DriverKind) and callable(obj):
            obj = obj()
        if not isinstance(obj, DriverKind):
            raise ConfigError("backend.kind", f"the driver {self.name!r} ({self.entry_point.value}) is a "
                              f"{type(obj).__name__}, not a drivers.registry.DriverKind")
        return obj

    def describe(self) -> dict[str, Any]:
        """``name``, ``package``, ``version``, ``entry_point``, ``summary``, ``settings`` (JSON-able)."""
        try:
            k = self.load()
            summary, settings, error = k.summary, _settings_doc(k.settings), None
        except Exception as exc:  # a broken plug-in is listed with its error, not a traceback
            summary, settings, error = "", [], f"{type(exc).__name__}: {exc}"
        return {"name": self.name, "package": self.package, "version": self.version,
                "entry_point": self.entry_point.value, "summary": summary, "settings": settings,
                "error": error}


def _settings_doc(cls: type | None) -> list[dict[str, Any]]:
    from plant_sim.schema import _builtin, describe

    return [] if cls is None else [{**d, "default": _builtin(d["default"])} for d in describe(cls)]


def installed() -> dict[str, Installed]:
    """Every kind registered under :data:`GROUP`, by name (the first registration of a name wins)."""
    out: dict[str, Installed] = {}
    for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name):
        if ep.name in out or not re.fullmatch(KIND_PATTERN, ep.name):
            continue
        dist = getattr(ep, "dist", None)
        out[ep.name] = Installed(ep.name, dist.metadata["Name"] if dist else None,
                                 dist.version if dist else None, ep)
    return out


def kind_names() -> list[str]:
    """The installed kinds' names, sorted."""
    return sorted(installed())


def kind(name: str, field: str = "backend.kind") -> DriverKind:
    """The installed kind ``name``; an unknown one is a :class:`ConfigError` naming ``field``
    and listing what is installed."""
    found = installed()
    if name not in found:
        raise ConfigError(field, f"no driver {name!r} is installed (installed: {', '.join(sorted(found))}; "
                                 f"`scanctl drivers` lists them)")
    return found[name].load()


def parse_kind_settings(k: DriverKind, name: str, raw: Any, field: str | None = None) -> Any:
    """The kind's settings from its raw ``backend.<name>`` section (``None``: its defaults), checked
    with the dotted field names; ``None`` for a kind without settings (a section given to it is
    refused)."""
    field = field or f"backend.{name}"
    if k.settings is None:
        if raw not in (None, {}):
            raise ConfigError(field, f"the {name} driver takes no settings")
        return None
    return parse_section(k.settings, raw, field)

