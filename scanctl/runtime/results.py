"""Results of a run: the per-tick channels (npz) and the metrics (JSON), written atomically."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.files import atomic_write

__all__ = ["save_json", "active_rms", "tracking_metrics", "rms_xy"]


def save_json(path: Path, obj: dict[str, Any]) -> Path:
    return atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=2).encode()))


def active_rms(w: np.ndarray, w_des: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Per-axis RMS of ``w_des - w`` over the active (pixel) samples."""
    e = (w_des - w)[active]
    return np.sqrt(np.mean(e**2, axis=0))


def tracking_metrics(w: np.ndarray, w_des: np.ndarray, active: np.ndarray) -> dict[str, Any]:
    """RMS and max error against the desired raster over the active (pixel) samples."""
    n = min(len(w), len(active))
    act = active[:n]
    if not act.any():
        nan = {"x": None, "y": None}
        return {"rms_error_m": nan, "max_error_m": nan}
    rms = active_rms(w[:n], w_des[:n], act)
    mx = np.max(np.abs((w_des[:n] - w[:n])[act]), axis=0)
    return {"rms_error_m": {"x": float(rms[0]), "y": float(rms[1])},
            "max_error_m": {"x": float(mx[0]), "y": float(mx[1])}}


def rms_xy(a: np.ndarray) -> dict[str, float]:
    r = np.sqrt(np.mean(a**2, axis=0)) if len(a) else np.zeros(2)
    return {"x": float(r[0]), "y": float(r[1])}
