"""Where the modes are, from the measurement: peaks of the weighted residual and their width.

The non-parametric start of the modal fit (:mod:`scanctl.identify.fit`). With no mode fitted the
residual is the FRF itself, and its largest weighted peak is the most visible resonance; with
some fitted, it is what they leave. The measure is the noise-normalised power of the four
entries, ``r(f) = ¼ Σ_ij |E_ij(f)|² / σ_ij(f)²`` (≈ 1 where only noise is left), smoothed over a
few bins: the peak picking on ``Σ |H_ij|²`` of experimental modal analysis (Ewins, *Modal
Testing*, 2000, §4.3), normalised by the measured noise so that a peak counts by how far it
stands above it. Its half-power width gives the damping, ``ζ ≈ Δf / (2 f)`` (ibid.; a split pair
reads as one wider peak, which the pair's fit then splits).

The design model says nothing of where a mode is; it seeds only the order of magnitude: which
branch of the sampling's fold a peak near Nyquist belongs to (:func:`unfold`: a mode above
Nyquist shows at its alias), judged from the design model's clusters scaled by the measured
first one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim.modal import ModalModel

__all__ = ["Peak", "PEAK_SNR", "residual_power", "next_peak", "design_clusters", "unfold"]

PEAK_SNR = 10.0  # a residual peak is a mode when its smoothed power stands this far above the noise's
SMOOTH_BINS = 5  # the running mean of the residual power (the noise's own peaks average out)
NEAR_FOLD = np.log(1.25)  # a peak stays where it is seen unless the design puts a mode this close


@dataclass(frozen=True)
class Peak:
    """A resonance in the residual: its bin frequency (as seen, Hz), the half-power damping and how
    far it stands above the noise (power ratio); ``edge``: at the band's top (a mode above it)."""

    f_hz: float
    zeta: float
    snr: float
    edge: bool


def residual_power(E: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """(F,) ``¼ Σ_ij |E_ij w_ij|²``: the residual's power per bin against the noise (1 at noise)."""
    return np.sum(np.abs(E * wt) ** 2, axis=(1, 2)) / 4.0


def _half_power(F: np.ndarray, p: np.ndarray, k: int) -> float:
    """The half-power width (Hz) of the peak of ``p`` at bin ``k``, at least one bin."""
    half = p >= p[k] / 2
    lo, hi = k, k
    while lo > 0 and half[lo - 1]:
        lo -= 1
    while hi < p.size - 1 and half[hi + 1]:
        hi += 1
    return max(float(F[min(hi + 1, p.size - 1)] - F[max(lo - 1, 0)]) / 2, float(F[1] - F[0]))


def next_peak(F: np.ndarray, E: np.ndarray, wt: np.ndarray, taken: np.ndarray) -> Peak | None:
    """The strongest resonance left in the residual ``E`` outside the ``taken`` bins, or ``None``
    when nothing stands ``PEAK_SNR`` above the noise.

    Parameters
    ----------
    F : (F,) bin frequencies.
    E : (F, 2, 2) the residual (m/V).
    wt : (F, 2, 2) the weights ``1 / σ``.
    taken : (F,) bins of the modes already fitted (their residual is theirs to fix).
    """
    r = residual_power(E, wt)
    rs = np.convolve(r, np.ones(SMOOTH_BINS) / SMOOTH_BINS, mode="same")
    rs[taken] = 0.0
    k = int(np.argmax(rs))
    if rs[k] < PEAK_SNR:
        return None
    edge = F[k] >= F[-1] - 0.01 * F[-1]
    width = _half_power(F, np.sum(np.abs(E) ** 2, axis=(1, 2)), k)
    return Peak(float(F[k]), float(np.clip(width / (2 * F[k]), 1e-4, 0.3)), float(rs[k]), bool(edge))


def design_clusters(design: ModalModel, participation: np.ndarray, f_top: float) -> np.ndarray:
    """The centres (Hz) of the design model's lateral clusters (modes within 2 % of each other,
    relative participation >= 1e-3) below ``f_top``: the order of magnitude of a tube's modes."""
    f = np.sort(design.f_hz[(participation >= 1e-3) & (design.f_hz < f_top)])
    out: list[list[float]] = []
    for v in f:
        if out and v <= 1.02 * out[-1][-1]:
            out[-1].append(v)
        else:
            out.append([v])
    return np.array([np.mean(c) for c in out])


def unfold(fa: float, fs: float, predicted: np.ndarray, f_top: float) -> float:
    """The frequency of a mode seen at ``fa`` in a response sampled at ``fs``: ``fa`` itself, or
    an alias ``k fs ± fa`` (below ``f_top``) when the design model, scaled by the measured first
    mode (``predicted``), puts a mode near that and none near ``fa`` (within 25 %)."""
    cands = [fa] + [c for k in (1, 2) for c in (k * fs - fa, k * fs + fa) if c < f_top]
    if predicted.size == 0:
        return fa
    dist = [float(np.min(np.abs(np.log(c / predicted)))) for c in cands]
    if dist[0] <= NEAR_FOLD:
        return fa
    return float(cands[int(np.argmin(dist))])
