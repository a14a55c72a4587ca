"""The scanner config (``configs/scanner-*.yaml``): what the instrument is, not what to scan.

::

    scanner:
      name: tube0
      design_model: tube-nominal.yaml   # relative to this file: tube YAML or model .npz
      plant_model: tube-test.yaml       # what the SIL plant simulates (never seen by the planner)
    amplifier:
      limit_v: 150.0                    # output range ±limit_v
      slew_v_per_s: 2.0e6
    controller: {...}                   # scanctl.config.controller.ControllerSettings
    sensor: {...}                       # plant_sim.chain.SensorSettings
    dac: {...}                          # plant_sim.chain.DacSettings
    loop: {...}                         # scanctl.config.loop.LoopSettings
    backend: {...}                      # plant_sim.sil.link.ZenohSettings
    daemon: {...}                       # scanctl.config.daemon.DaemonSettings
    limits: {...}                       # scanctl.config.limits.LimitSettings (memory, disk of a job)

Every section is declared once, in this package (the plant's sensor, DAC and backend in
``plant_sim``, below it), and the whole file is checked when it is loaded: a bad key anywhere
fails at once with its dotted name and the reason.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from plant_sim.chain import DacSettings, SensorSettings
from plant_sim.files import shipped_configs
from plant_sim.modal import ModalModel
from plant_sim.schema import (
    ConfigError,
    optional,
    parse_section,
    positive,
    read_yaml,
    section,
    section_schema,
    setting,
    typed,
)
from plant_sim.sil.link import ZenohSettings, backend_fields, parse_backend
from scanctl.config.controller import ControllerSettings, parse_controller
from scanctl.config.daemon import DaemonSettings, parse_daemon
from scanctl.config.limits import LimitSettings
from scanctl.config.loop import LoopSettings

__all__ = ["SECTIONS", "KEY_CHARS", "ScannerSection", "Amplifier", "ScannerFile", "ScannerConfig",
           "default_configs_dir", "check_scanner_name", "parse_scanner", "load_scanner", "scanner_schema"]

KEY_CHARS = set("/*$#?")  # what a Zenoh key chunk may not hold


def _model_name(raw: Any, field_: str) -> str:
    if not isinstance(raw, str) or not raw:
        raise ConfigError(field_, f"must be a file name, got {raw!r}")
    if Path(raw).suffix not in (".yaml", ".yml", ".npz"):
        raise ConfigError(field_, f"must be a tube config .yaml or a model .npz, got {raw!r}")
    return raw


def _name(raw: Any, field_: str) -> str:
    return check_scanner_name(raw, field_)


typed(_model_name, {"type": "string", "pattern": r"\.(ya?ml|npz)$"})
_NO_KEY = re.escape("".join(sorted(KEY_CHARS)))
typed(_name, {"type": "string", "pattern": rf"^[^\s{_NO_KEY}]([^{_NO_KEY}]*[^\s{_NO_KEY}])?$"})


@dataclass(frozen=True)
class ScannerSection:
    """The ``scanner`` section: the instrument's name and its models (paths relative to the file)."""

    name: str = setting(parse=_name, doc="the scanner's name: its keys are scanctl/<name>/...")
    design_model: str = setting(parse=_model_name, doc="tube config .yaml or model .npz the planner and "
                                "the controller design use")
    plant_model: str | None = setting(None, optional(_model_name),
                                      "what the simulated plant is (never seen by the planner)")


@dataclass(frozen=True)
class Amplifier:
    """The ``amplifier`` section: what the high-voltage amplifier can give the tube."""

    limit_v: float = setting(parse=positive, doc="output range ±limit_v, V")
    slew_v_per_s: float = setting(parse=positive, doc="slew-rate limit, V/s")


def _controller(raw: Any, field_: str) -> ControllerSettings:
    return parse_controller(raw, field_)


typed(_controller, {"anyOf": [{"const": "auto"}, section_schema(ControllerSettings)]})


@dataclass(frozen=True)
class ScannerFile:
    """A scanner file as written: the instrument, its amplifier and the optional sections, each
    declared once (here in scanctl.config, or in plant_sim). Paths are resolved by
    :func:`parse_scanner`."""

    scanner: ScannerSection = setting(parse=section(ScannerSection), doc="the instrument's name and models")
    amplifier: Amplifier = setting(parse=section(Amplifier), doc="what the amplifier can give the tube")
    controller: ControllerSettings = setting(ControllerSettings(), _controller,
                                             "feedback: fixed gains, or auto (designed for each job)")
    sensor: SensorSettings = setting(SensorSettings(), section(SensorSettings), "the displacement sensor")
    dac: DacSettings = setting(DacSettings(), section(DacSettings), "the DAC and the amplifier's gain")
    loop: LoopSettings = setting(LoopSettings(), section(LoopSettings), "the fixed-period loop")
    backend: ZenohSettings = setting(ZenohSettings(), backend_fields,
                                     "the backend scanctl run uses, and its Zenoh session")
    daemon: DaemonSettings = setting(DaemonSettings(), section(DaemonSettings), "the job daemon")
    limits: LimitSettings = setting(LimitSettings(), section(LimitSettings), "what one job may cost")


# the optional sections
SECTION_TYPES: dict[str, type] = {f.name: type(f.default) for f in fields(ScannerFile)
                                  if f.name not in ("scanner", "amplifier")}
SECTIONS = tuple(SECTION_TYPES)


def default_configs_dir() -> Path:
    """The shipped ``configs/`` (the repository's, or the installed package's copy)."""
    return shipped_configs()


@dataclass(frozen=True)
class ScannerConfig:
    """A loaded, fully checked scanner config; model paths are absolute.

    ``sections`` keeps the raw mapping of each optional section as written (for provenance
    and for tools that rewrite a config); the typed fields are what the runtime uses.
    """

    name: str
    path: Path
    design_model_path: Path
    plant_model_path: Path | None
    limit_v: float
    slew_v_per_s: float
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    sensor: SensorSettings = field(default_factory=SensorSettings)
    dac: DacSettings = field(default_factory=DacSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    backend: ZenohSettings = field(default_factory=ZenohSettings)
    daemon: DaemonSettings = field(default_factory=DaemonSettings)
    limits: LimitSettings = field(default_factory=LimitSettings)
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def amp_gain(self) -> float:
        """Tube volts per commanded volt (``dac.amp_gain``)."""
        return self.dac.amp_gain

    @property
    def command_limit_v(self) -> float:
        """The commanded range that gives the amplifier's ±``limit_v`` at the tube (V)."""
        return self.limit_v / self.dac.amp_gain

    @property
    def backend_kind(self) -> str | None:
        """``backend.kind``: the backend ``scanctl run`` uses when none is given."""
        return self.backend.kind

    def design_model(self) -> ModalModel:
        """The design model (built or taken from the model cache)."""
        from plant_sim.cache import model_from

        return model_from(self.design_model_path)


def _model_path(raw: str, field_: str, base: Path) -> Path:
    p = Path(raw)
    p = (p if p.is_absolute() else base / p).resolve()
    if not p.is_file():
        raise ConfigError(field_, f"file not found: {p}")
    return p


def parse_scanner(raw: Any, path: str | Path) -> ScannerConfig:
    """Validate a raw mapping, every section; model paths are resolved relative to ``path``'s folder."""
    f = parse_section(ScannerFile, raw, "")
    base = Path(path).resolve().parent
    design = _model_path(f.scanner.design_model, "scanner.design_model", base)
    plant = f.scanner.plant_model
    plant = None if plant is None else _model_path(plant, "scanner.plant_model", base)
    # as written (checked above: a mapping, null, or the controller's short "auto")
    sections = {key: {} if raw.get(key) is None else {"gains": "auto"} if raw[key] == "auto"
                else dict(raw[key]) for key in SECTIONS}
    _, backend = parse_backend(raw.get("backend"), base)  # its zenoh_config relative to the file
    return ScannerConfig(
        f.scanner.name, Path(path).resolve(), design, plant, f.amplifier.limit_v, f.amplifier.slew_v_per_s,
        controller=f.controller, sensor=f.sensor, dac=f.dac, loop=f.loop, backend=backend,
        daemon=parse_daemon(raw.get("daemon"), base, f.scanner.name), limits=f.limits, sections=sections,
    )


def check_scanner_name(name: Any, field: str) -> str:
    """A scanner's name: a non-empty string that is one Zenoh key chunk (it becomes
    ``scanctl/<name>/…``), or a :class:`ConfigError` naming ``field``."""
    if not isinstance(name, str) or not name:
        raise ConfigError(field, f"must be a non-empty string, got {name!r}")
    bad = sorted(KEY_CHARS & set(name))
    if bad or name != name.strip():
        raise ConfigError(field, f"{name!r} is not one key chunk of scanctl/<name>/...: no spaces at "
                          f"its ends and none of {' '.join(sorted(KEY_CHARS))}")
    return name


def load_scanner(path: str | Path) -> ScannerConfig:
    """Read and validate a scanner config file."""
    return parse_scanner(read_yaml(path, "scanner config"), path)


def scanner_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a scanner file, from the same declarations the loader
    checks with. Model files, results folders and Zenoh files are checked to exist only on load."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "scanctl scanner config",
            **section_schema(ScannerFile, nullable=False)}
