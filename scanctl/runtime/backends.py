"""The backends a run can drive: every installed driver kind (entry point group
``scanctl.drivers``, :mod:`drivers.registry`), of which the project ships ``sim`` (the
in-process plant) and ``zenoh`` (a plant process reached over Zenoh, SIL).

``backend.kind`` (or ``--backend``) names the kind; a plug-in's settings are the scanner's
``backend.<kind>:`` section, checked against the kind's declared settings before any voltage.

With an endpoint (``--plant-endpoint`` or ``backend.endpoint``) the driver uses a plant that
is already running; without one it starts ``plant-sim serve`` itself on a free loopback port,
with the scanner's plant model, range, sensor and DAC, and ends it after the job.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivers.base import Driver
from drivers.registry import DriverContext, DriverKind, installed, kind, parse_kind_settings
from drivers.zenoh_driver import ZenohDriver
from drivers.zenoh_embedded import EmbeddedPlant
from plant_sim.schema import ConfigError
from plant_sim.sil.link import ZenohSettings, parse_backend, parse_endpoint, zenoh_config_path
from scanctl.runtime.run import RunSetup, sim_driver

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "SIM", "ZENOH", "backend_settings", "plant_model_file",
           "embedded_args", "zenoh_driver", "driver_factory", "driver_context", "plugin_factory"]


def backend_settings(s: RunSetup, endpoint: str | None = None, zenoh_config: str | None = None,
                     name: str | None = None) -> ZenohSettings:
    """The scanner's ``backend`` section with the command line's overrides."""
    b = s.scanner.backend
    if endpoint is not None:
        b = replace(b, endpoint=parse_endpoint(endpoint, "--plant-endpoint"))
    if zenoh_config is not None:
        b = replace(b, zenoh_config=zenoh_config_path(zenoh_config, "--zenoh-config"))
    if name is not None:
        b = replace(b, name=name)
        parse_backend({"name": name}, field="--plant-name")
    return b


def plant_model_file(s: RunSetup) -> Path:
    """The plant model as a ``.npz`` (a tube YAML is built or taken from the cache first)."""
    p = s.scanner.plant_model_path
    if p is None:
        raise ConfigError("scanner.plant_model", "the embedded zenoh plant needs a plant model")
    if p.suffix == ".npz":
        return p
    from plant_sim.cache import build_cached
    from plant_sim.fe.tube_config import load_tube_config

    return build_cached(load_tube_config(p))[1]


def embedded_args(s: RunSetup, b: ZenohSettings, Ts: float) -> list[str]:
    """``plant-sim serve`` flags reproducing the scanner's plant (floats as exact reprs)."""
    se, d = s.sensor, s.dac
    args = ["--model", str(plant_model_file(s)), "--name", b.name, "--clock", s.loop.clock,
            "--rate-hz", repr(1.0 / Ts), "--limit-v", repr(s.scanner.command_limit_v),
            "--noise-m", repr(se.noise_m), "--adc-bits", str(se.adc_bits),
            "--adc-range-m", repr(se.adc_range_m), "--seed", str(se.seed),
            "--dac-bits", str(d.bits), "--amp-gain", repr(d.amp_gain),
            "--lease-ms", str(b.lease_ms or 0)]
    if b.zenoh_config is not None:
        args += ["--zenoh-config", str(b.zenoh_config)]
    if s.loop.clock == "realtime" and s.loop.fifo_priority is not None and _cores() >= 3:
        # the plant keeps time as the loop does; with two cores, two SCHED_FIFO spinners (the loop's
        # and the plant's) would leave no core to anything else, the plant's own Zenoh session included
        args += ["--fifo-priority", str(s.loop.fifo_priority)]
    return args


def _cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def zenoh_driver(s: RunSetup, Ts: float, *, endpoint: str | None = None, zenoh_config: str | None = None,
                 name: str | None = None) -> ZenohDriver:
    """Driver factory ``(RunSetup, Ts) -> Driver`` of the zenoh backend (keywords: CLI overrides)."""
    b = backend_settings(s, endpoint, zenoh_config, name)
    launcher = (None if b.endpoint is not None else
                EmbeddedPlant(embedded_args(s, b, Ts), b.name, avoid_cpu=s.loop.cpu))
    return ZenohDriver(b, Ts, s.scanner.command_limit_v, seed=s.sensor.seed, clock=s.loop.clock,
                       amp_gain=s.dac.amp_gain, adc_range_m=s.sensor.adc_range_m, launcher=launcher)


def _zenoh_output_v(drv: ZenohDriver) -> tuple[float, float]:
    """What the plant process holds now, as its status reports it."""
    ux, uy = drv.control("status")["held_v"]
    return float(ux), float(uy)


def _zenoh_lose(drv: ZenohDriver) -> None:
    """Kill the embedded plant process (test hook of ``driver check``)."""
    proc = getattr(drv.launcher, "proc", None)
    if proc is None:
        raise RuntimeError("only an embedded plant can be lost on purpose")
    proc.kill()
    proc.wait(10)


SIM = DriverKind(lambda c: sim_driver(c.setup, c.Ts), "the in-process plant (the scanner's plant model)")
ZENOH = DriverKind(lambda c: zenoh_driver(c.setup, c.Ts),
                   "a plant process over Zenoh (SIL): embedded on a free loopback port, or at "
                   "backend.endpoint",
                   output_v=_zenoh_output_v, lose=_zenoh_lose,
                   watchdog_s=lambda d: d.control("status").get("watchdog_s"))


class _Installed(Mapping):
    """The installed kinds by name, looked up when asked (a package installed later is seen)."""

    def __getitem__(self, name: str):
        return installed()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(installed())

    def __len__(self) -> int:
        return len(installed())


BACKENDS: Mapping[str, Any] = _Installed()
DEFAULT_BACKEND = "zenoh"  # the plant as its own process; ``sim`` keeps it in-process


def driver_context(s: RunSetup, Ts: float, settings: Any = None) -> DriverContext:
    """The :class:`DriverContext` of a run (frame) of setup ``s`` at period ``Ts``."""
    sc = s.scanner
    return DriverContext(Ts=float(Ts), limit_v=sc.command_limit_v, amp_gain=s.dac.amp_gain,
                         slew_v_per_s=sc.slew_v_per_s, adc_range_m=s.sensor.adc_range_m, clock=s.loop.clock,
                         seed=s.sensor.seed, settings=settings, scanner_path=getattr(sc, "path", None),
                         setup=s)


def kind_settings(name: str, k: DriverKind, s: RunSetup) -> Any:
    """The kind's settings from the scanner's ``backend.<name>`` section (checked)."""
    sections = s.scanner.backend.sections or {}
    return parse_kind_settings(k, name, sections.get(name))


def plugin_factory(name: str, k: DriverKind):
    """Driver factory ``(RunSetup, Ts) -> Driver`` of a plug-in kind."""
    def factory(s: RunSetup, Ts: float) -> Driver:
        return k.build(driver_context(s, Ts, kind_settings(name, k, s)))

    factory.kind = name  # type: ignore[attr-defined]
    return factory


def driver_factory(kind_name: str | None, scanner_kind: str | None = None, *, endpoint: str | None = None,
                   zenoh_config: str | None = None, name: str | None = None):
    """The driver factory of backend ``kind_name`` (else the scanner's ``backend.kind``, else
    zenoh); the keywords are command-line overrides of the zenoh backend. An unknown kind is a
    :class:`ConfigError` naming ``backend.kind`` (``--backend`` when given there) and listing the
    installed kinds."""
    field = "--backend" if kind_name else "backend.kind"
    kind_name = kind_name or scanner_kind or DEFAULT_BACKEND
    k = kind(kind_name, field)
    if k is ZENOH:
        return functools.partial(zenoh_driver, endpoint=endpoint, zenoh_config=zenoh_config, name=name)
    if k is SIM:
        return sim_driver
    return plugin_factory(kind_name, k)
