"""The feedforward table the fixed-period loop plays, and its ``.npz`` file.

Sample ``n`` is at ``t_n = n / rate_hz``. ``u_ff[n]`` and ``u_unc[n]`` are held over
``[t_n, t_{n+1})`` (ZOH); ``w_ref[n]`` and ``w_des[n]`` are the outputs expected at ``t_n``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.files import read_npz, save_npz
from plant_sim.schema import ConfigError

__all__ = ["ARRAYS_2D", "FORMAT", "FeedforwardTable", "validate", "load_table"]

ARRAYS_2D = ("u_ff", "w_ref", "w_des", "u_unc")
FORMAT = "scanctl-ff-1"


@dataclass
class FeedforwardTable:
    """Planned voltages and references of one raster job (SI units).

    Attributes
    ----------
    t : (N,) s
    u_ff : (N, 2) V
        Flatness-based feedforward (eq. 13), columns u_x, u_y.
    w_ref : (N, 2) m
        Model-consistent reference ``w* = N(d/dt) y*`` the design model produces.
    w_des : (N, 2) m
        The ideal raster (sharp triangle and staircase; smooth approach/return).
    u_unc : (N, 2) V
        Uncompensated baseline of Fig. 5: ``w_des`` over the static gain.
    active : (N,) bool
        Constant-velocity tracking sections, where pixels are taken.
    line : (N,) int
        Line index, -1 outside lines (approach, return).
    rate_hz : float
    job_hash, model_hash : str
    meta : dict
        JSON-able: transition used, warnings, planner settings, peaks ...
    """

    t: np.ndarray
    u_ff: np.ndarray
    w_ref: np.ndarray
    w_des: np.ndarray
    u_unc: np.ndarray
    active: np.ndarray
    line: np.ndarray
    rate_hz: float
    job_hash: str
    model_hash: str
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self, "table")

    @property
    def samples(self) -> int:
        return int(self.t.size)

    @property
    def Ts(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def duration_s(self) -> float:
        return self.samples / self.rate_hz

    def save(self, path: str | Path) -> Path:
        """Write atomically (temp file in the same folder + ``os.replace``)."""
        arrays = {name: getattr(self, name) for name in ("t", *ARRAYS_2D, "active", "line")}
        arrays.update(
            rate_hz=np.array(self.rate_hz),
            job_hash=np.array(self.job_hash),
            model_hash=np.array(self.model_hash),
            meta=np.array(json.dumps(self.meta, sort_keys=True)),
            format=np.array(FORMAT),
        )
        return save_npz(path, arrays)


def validate(tab: FeedforwardTable, where: str) -> None:
    """Shapes, dtypes and values; errors name the array."""
    t = np.asarray(tab.t, float)
    if t.ndim != 1 or t.size < 2:
        raise ConfigError(f"{where}.t", f"must be a 1-D array of >= 2 samples, got shape {t.shape}")
    n = t.size
    if not (isinstance(tab.rate_hz, int | float | np.floating) and np.isfinite(tab.rate_hz)
            and tab.rate_hz > 0):
        raise ConfigError(f"{where}.rate_hz", f"must be a finite number > 0, got {tab.rate_hz!r}")
    rate = float(tab.rate_hz)
    if not np.allclose(t, np.arange(n) / rate, rtol=0, atol=1e-6 / rate):
        raise ConfigError(f"{where}.t", "must be n / rate_hz")
    for name in ARRAYS_2D:
        a = np.asarray(getattr(tab, name), float)
        if a.shape != (n, 2):
            raise ConfigError(f"{where}.{name}", f"must have shape ({n}, 2), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{where}.{name}", "contains NaN or inf")
        setattr(tab, name, a)
    active = np.asarray(tab.active)
    if active.shape != (n,) or active.dtype != bool:
        raise ConfigError(f"{where}.active", f"must be a bool array of shape ({n},), "
                          f"got {active.dtype} {active.shape}")
    line = np.asarray(tab.line)
    if line.shape != (n,) or not np.issubdtype(line.dtype, np.integer):
        raise ConfigError(f"{where}.line", f"must be an int array of shape ({n},), "
                          f"got {line.dtype} {line.shape}")
    if np.any(line < -1) or np.any(active & (line < 0)):
        raise ConfigError(f"{where}.line", "must be >= -1, and >= 0 wherever active")
    for name in ("job_hash", "model_hash"):
        if not isinstance(getattr(tab, name), str) or not getattr(tab, name):
            raise ConfigError(f"{where}.{name}", "must be a non-empty string")
    if not isinstance(tab.meta, dict):
        raise ConfigError(f"{where}.meta", f"must be a mapping, got {type(tab.meta).__name__}")
    tab.t, tab.active, tab.line, tab.rate_hz = t, active, line.astype(np.int64), rate


def load_table(path: str | Path) -> FeedforwardTable:
    """Read a table ``.npz``; a missing, broken or incomplete file names what is wrong."""
    where = str(path)
    data = read_npz(path, "table")
    need = ("t", *ARRAYS_2D, "active", "line", "rate_hz", "job_hash", "model_hash", "meta")
    for key in need:
        if key not in data:
            raise ConfigError(f"{where}:{key}", "array missing from table file")
    fmt = str(data.get("format", ""))
    if fmt != FORMAT:
        raise ConfigError(f"{where}:format", f"expected {FORMAT!r}, got {fmt!r}")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{where}:meta", f"not valid JSON: {exc}") from exc
    try:
        return FeedforwardTable(
            data["t"], data["u_ff"], data["w_ref"], data["w_des"], data["u_unc"],
            data["active"], data["line"], float(data["rate_hz"]), str(data["job_hash"]),
            str(data["model_hash"]), meta)
    except ConfigError as exc:
        raise ConfigError(f"{where}:{exc.field.split('.', 1)[-1]}", exc.reason) from exc
    except (TypeError, ValueError) as exc:
        raise ConfigError(where, f"malformed table: {exc}") from exc
