"""Tracking metrics every stage shares (the run's results, the gain design's objective): a leaf
module that imports nothing from scanctl."""

from __future__ import annotations

import numpy as np

__all__ = ["active_rms"]


def active_rms(w: np.ndarray, w_des: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Per-axis RMS of ``w_des - w`` over the active (pixel) samples."""
    e = (w_des - w)[active]
    return np.sqrt(np.mean(e**2, axis=0))
