"""The backends a run can drive: ``sim`` (the in-process plant) and ``zenoh`` (a plant process
reached over Zenoh, SIL).

With an endpoint (``--plant-endpoint`` or ``backend.endpoint``) the driver uses a plant that
is already running; without one it starts ``plant-sim serve`` itself on a free loopback port,
with the scanner's plant model, range, sensor and DAC, and ends it after the job.
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

from drivers.zenoh_driver import ZenohDriver
from drivers.zenoh_embedded import EmbeddedPlant
from plant_sim.schema import ConfigError
from plant_sim.sil.link import ZenohSettings, parse_backend, parse_endpoint, zenoh_config_path
from scanctl.runtime.run import RunSetup, sim_driver

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "backend_settings", "plant_model_file", "embedded_args",
           "zenoh_driver", "driver_factory"]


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
    return args


def zenoh_driver(s: RunSetup, Ts: float, *, endpoint: str | None = None, zenoh_config: str | None = None,
                 name: str | None = None) -> ZenohDriver:
    """Driver factory ``(RunSetup, Ts) -> Driver`` of the zenoh backend (keywords: CLI overrides)."""
    b = backend_settings(s, endpoint, zenoh_config, name)
    launcher = None if b.endpoint is not None else EmbeddedPlant(embedded_args(s, b, Ts), b.name)
    return ZenohDriver(b, Ts, s.scanner.command_limit_v, seed=s.sensor.seed, clock=s.loop.clock,
                       amp_gain=s.dac.amp_gain, adc_range_m=s.sensor.adc_range_m, launcher=launcher)


BACKENDS = {"sim": sim_driver, "zenoh": zenoh_driver}
DEFAULT_BACKEND = "zenoh"  # the plant as its own process; ``sim`` keeps it in-process


def driver_factory(kind: str | None, scanner_kind: str | None = None, *, endpoint: str | None = None,
                   zenoh_config: str | None = None, name: str | None = None):
    """The driver factory of backend ``kind`` (else the scanner's ``backend.kind``, else zenoh);
    the keywords are command-line overrides of the zenoh backend."""
    kind = kind or scanner_kind or DEFAULT_BACKEND
    if kind == "zenoh":
        return functools.partial(zenoh_driver, endpoint=endpoint, zenoh_config=zenoh_config, name=name)
    return BACKENDS[kind]
