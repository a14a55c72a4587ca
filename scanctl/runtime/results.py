"""Results of a run: the per-tick channels (npz) and the metrics (JSON), written atomically."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.files import atomic_write
from scanctl.metrics import active_rms

__all__ = ["save_json", "tracking_metrics", "rms_xy", "saturation", "run_arrays"]


def save_json(path: Path, obj: dict[str, Any]) -> Path:
    return atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=2).encode()))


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


def saturation(u: np.ndarray, limit_v: float, clamps: int, Ts: float) -> dict[str, Any]:
    """How long the outputs sat at the amplifier's limit: a clamped scan is not a clean one.

    Parameters
    ----------
    u : (N, 2) the voltages sent (after the driver's clamp), V.
    limit_v : the range ±limit_v, V.
    clamps : commands the driver clamped.
    Ts : the period, s.
    """
    at = np.abs(u) >= limit_v * (1 - 1e-12) if len(u) else np.zeros((0, 2), bool)
    ticks = at.sum(axis=0) if len(u) else np.zeros(2, int)
    return {"saturated": bool(clamps > 0 or at.any()), "clamps": int(clamps),
            "ticks_at_limit": {"x": int(ticks[0]), "y": int(ticks[1])},
            "time_at_limit_s": {"x": float(ticks[0] * Ts), "y": float(ticks[1] * Ts)}}


def run_arrays(rec: dict[str, np.ndarray], table: Any, ticks: int) -> dict[str, np.ndarray]:
    """The per-tick arrays of ``run.npz``, all of one length: the job's ticks, then the stop ramp.

    The table's ``w_des``, ``active`` and ``line`` cover the ticks that ran; the ramp's ticks have
    no desired position (NaN), are not active, belong to no line (-1) and are marked ``ramp``.
    """
    n = len(rec["t"])
    out = dict(rec)
    w_des = np.full((n, 2), np.nan)
    w_des[:ticks] = table.w_des[:ticks]
    active = np.zeros(n, bool)
    active[:ticks] = table.active[:ticks]
    line = np.full(n, -1, dtype=table.line.dtype)
    line[:ticks] = table.line[:ticks]
    ramp = np.zeros(n, bool)
    ramp[ticks:] = True
    out.update(w_des=w_des, active=active, line=line, ramp=ramp)
    return out
