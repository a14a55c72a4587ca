"""The scanner config (``configs/scanner-*.yaml``): what the instrument is, not what to scan.

::

    scanner:
      name: tube0
      design_model: tube-nominal.yaml   # relative to this file: tube YAML or model .npz
      plant_model: tube-test.yaml       # what the SIL plant simulates (never seen by the planner)
    amplifier:
      limit_v: 150.0                    # output range ±limit_v
      slew_v_per_s: 2.0e6
    controller: {...}                   # raw sections: validated by the runtime
    sensor: {...}
    dac: {...}
    loop: {...}
    backend: {...}
    daemon: {...}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError, check_keys, mapping, positive, read_yaml

RAW_SECTIONS = ("controller", "sensor", "dac", "loop", "backend", "daemon")


def default_configs_dir() -> Path:
    """``configs/`` of the repository."""
    return Path(__file__).resolve().parents[1] / "configs"


@dataclass(frozen=True)
class ScannerConfig:
    name: str
    path: Path
    design_model_path: Path
    plant_model_path: Path | None
    limit_v: float
    slew_v_per_s: float
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)

    def design_model(self) -> ModalModel:
        """The design model (built or taken from the model cache)."""
        from plant_sim.cache import model_from

        return model_from(self.design_model_path)


def _model_path(raw: Any, field_: str, base: Path) -> Path:
    if not isinstance(raw, str) or not raw:
        raise ConfigError(field_, f"must be a file name, got {raw!r}")
    p = Path(raw)
    p = (p if p.is_absolute() else base / p).resolve()
    if p.suffix not in (".yaml", ".yml", ".npz"):
        raise ConfigError(field_, f"must be a tube config .yaml or a model .npz, got {raw!r}")
    if not p.is_file():
        raise ConfigError(field_, f"file not found: {p}")
    return p


def parse_scanner(raw: Any, path: Path) -> ScannerConfig:
    """Validate a raw mapping; model paths are resolved relative to ``path``'s folder."""
    raw = mapping(raw, "")
    check_keys(raw, "", {"scanner", "amplifier"}, set(RAW_SECTIONS))
    base = Path(path).resolve().parent
    sc = mapping(raw["scanner"], "scanner")
    check_keys(sc, "scanner", {"name", "design_model"}, {"plant_model"})
    name = sc["name"]
    if not isinstance(name, str) or not name:
        raise ConfigError("scanner.name", f"must be a non-empty string, got {name!r}")
    design = _model_path(sc["design_model"], "scanner.design_model", base)
    plant = sc.get("plant_model")
    plant = None if plant is None else _model_path(plant, "scanner.plant_model", base)
    amp = mapping(raw["amplifier"], "amplifier")
    check_keys(amp, "amplifier", {"limit_v", "slew_v_per_s"}, set())
    limit = positive(amp["limit_v"], "amplifier.limit_v")
    slew = positive(amp["slew_v_per_s"], "amplifier.slew_v_per_s")
    sections: dict[str, dict[str, Any]] = {}
    for key in RAW_SECTIONS:
        value = raw.get(key)
        sections[key] = {} if value is None else dict(mapping(value, key))
    return ScannerConfig(name, Path(path).resolve(), design, plant, limit, slew, sections)


def load_scanner(path: str | Path) -> ScannerConfig:
    """Read and validate a scanner config file."""
    return parse_scanner(read_yaml(path, "scanner config"), path)
