"""Periodic multisine excitation of one axis at a time.

A multisine with flat amplitude on every bin of a period of ``n`` samples up to ``f_max`` and
Schroeder phases (Schroeder, IEEE Trans. Inf. Theory 16:85, 1970: a low crest factor), repeated
for whole periods, so the steady-state response is periodic too and its DFT has no leakage
(Pintelon & Schoukens, *System Identification: a Frequency Domain Approach*, 2012, ch. 2–3).
Exciting one axis after the other gives each column of the 2×2 FRF on every bin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Multisine", "multisine", "schedule"]


@dataclass(frozen=True)
class Multisine:
    """One period of the excitation and the bins it carries.

    Attributes
    ----------
    u : (n,) the voltage of one period, unit amplitude per bin (V per V of ``amplitude``).
    bins : the DFT bins excited (1 .. k_max).
    n : samples per period.
    """

    u: np.ndarray
    bins: np.ndarray
    n: int


def multisine(n: int, k_max: int) -> Multisine:
    """A period of ``n`` samples with unit-amplitude cosines on bins ``1 .. k_max``, Schroeder
    phases ``φ_k = -π k (k - 1) / k_max``."""
    k = np.arange(1, k_max + 1)
    spec = np.zeros(n // 2 + 1, complex)
    spec[k] = np.exp(-1j * np.pi * k * (k - 1) / k_max) * n / 2
    return Multisine(np.fft.irfft(spec, n), k, n)


def schedule(ms: Multisine, amplitude: float, settle_periods: int, periods: int) -> np.ndarray:
    """The (N, 2) table: x excited for ``settle_periods + periods``, then y likewise; every
    sample of it ``amplitude`` × the multisine (the settling periods are discarded later)."""
    one = np.tile(ms.u * amplitude, settle_periods + periods)
    z = np.zeros_like(one)
    return np.vstack([np.column_stack([one, z]), np.column_stack([z, one])])
