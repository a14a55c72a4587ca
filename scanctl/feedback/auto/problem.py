"""The design problem: the basis, the frequency grids and the family's responses on them.

Two grids: the LP's (a few hundred frequencies, where the bounds are imposed) and a fine one (where
every iterate is checked; a bound broken there becomes a cutting plane of the next LP). Both are
log-spaced to Nyquist, dense around every mode and the job's harmonics. The family: ``P_(d,g)``
(:func:`.family.scaled_model`) at ``d = 0, ±uncertainty`` for ``|S| <= ms_max`` and
``d = ±stability_range`` for stability with a margin; ``g = ±gain_uncertainty``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.modal import ModalModel
from scanctl.config.controller import AutoSettings
from scanctl.feedback.auto.basis import Basis, shaping_poles
from scanctl.feedback.auto.family import AxisModel, axis_models, scaled_model
from scanctl.feedback.auto.method import MAX_ACTIVE

__all__ = ["Problem", "frequency_grid", "bin_weights", "choose_harmonics", "build_problem", "base_weights",
           "first_mode_hz"]


@dataclass
class Problem:
    """Everything an LP step needs besides the current parameters."""

    basis: Basis
    f: np.ndarray  # LP grid
    Phi: np.ndarray
    G_perf: list[np.ndarray]
    G_stab: list[np.ndarray]
    w: np.ndarray  # weight per grid frequency (sums to 1)
    f_fine: np.ndarray
    Phi_fine: np.ndarray
    G_perf_fine: list[np.ndarray]
    G_stab_fine: list[np.ndarray]
    stab_models: list[ModalModel]
    perf_models: list[ModalModel]
    ms_max: float
    k_max: float
    harm_index: np.ndarray  # basis parameter index of each resonator's Re c
    harm_T: Any = None  # theta -> the loop each resonator sees, G / (1 + G K_rest), at its frequency
    plants_perf: Any = None  # f -> the frequency family's G z^-1 at f (for cutting planes)
    plants_stab: Any = None
    G0_loop: float = 0.0  # static gain of the loop model


def first_mode_hz(model: ModalModel) -> float:
    """The first x-excited mode (Hz), else the first mode."""
    xm = model.modes_of("x")
    return float(model.f_hz[xm[0]]) if xm.size else float(model.f_hz[0])


def frequency_grid(model: ModalModel, Ts: float, harmonics: np.ndarray, lobe: float, span: float, n_log: int,
                   n_mode: int, n_harm: int, f_lo: float) -> np.ndarray:
    """Log-spaced frequencies from ``f_lo`` to Nyquist, ``n_mode`` across ``±span`` of every mode
    the axes see, ``n_harm`` on each side of every harmonic (out to 4 lobes) and between them;
    never on a resonator's pole."""
    nyq = 0.5 / Ts
    f = [np.geomspace(f_lo, 0.995 * nyq, n_log)]
    f1 = float(model.f_hz[0])
    f.append(np.geomspace(0.1 * f1, min(8 * f1, 0.995 * nyq), n_log))  # where the loop has gain
    r = np.abs(model.c[0] * model.b[:, 0]) + np.abs(model.c[1] * model.b[:, 1])
    modes = model.f_hz[r > 1e-9 * r.max()]
    for fk in modes[modes * (1 - span) < nyq]:
        f.append(np.linspace((1 - span) * fk, min((1 + span) * fk, 0.995 * nyq), n_mode))
    off = np.geomspace(0.01, 4.0, n_harm) * lobe
    for h in harmonics:
        f.append(h + off)
        f.append(h - off)
    hs = np.sort(np.concatenate([[0.0], harmonics]))
    for a, b in zip(hs[:-1], hs[1:], strict=True):  # between resonators, where |S| bulges
        f.append(np.linspace(a, b, n_harm + 2)[1:-1])
    f = np.unique(np.concatenate(f))
    f = f[(f >= f_lo) & (f < 0.999 * nyq)]
    # never on a resonator pole
    for h in harmonics:
        f = f[np.abs(f - h) > 1e-3 * lobe]
    return f


def bin_weights(f_grid: np.ndarray, f_bins: np.ndarray, power: np.ndarray) -> np.ndarray:
    """Each FFT bin's power onto its nearest grid frequency (in log frequency)."""
    lg, lb = np.log(f_grid), np.log(np.maximum(f_bins, f_grid[0]))
    i = np.clip(np.searchsorted(lg, lb), 1, lg.size - 1)
    i -= (lb - lg[i - 1]) < (lg[i] - lb)
    return np.bincount(i, weights=power, minlength=f_grid.size)


def choose_harmonics(fr: np.ndarray, P: np.ndarray, f_fast: float, lobe: float, n_max: int,
                     f_max: float) -> np.ndarray:
    """The ``n_max`` harmonics of ``f_fast`` below ``f_max`` that carry the most power (±lobe).

    Parameters
    ----------
    fr, P : the error's bin frequencies and power (:meth:`.channels.ErrorChannels.power`).
    f_fast : the fast axis's line frequency.
    lobe : the half-width over which a harmonic's power is summed.
    n_max : ``controller.auto.harmonics``.
    f_max : no resonator above this.
    """
    ks = np.arange(1, int(f_max / f_fast) + 1)
    if n_max == 0 or ks.size == 0:
        return np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(P)])
    e = np.array([cum[np.searchsorted(fr, k * f_fast + lobe)] - cum[np.searchsorted(fr, k * f_fast - lobe)]
                  for k in ks])
    keep = ks[np.argsort(-e)[:n_max]]
    keep = keep[e[keep - 1] > 1e-5]
    return np.sort(keep * f_fast).astype(float)


def _resonator_loops(basis: Basis, model: ModalModel, Ts: float, harmonics: np.ndarray):
    """``theta -> T_h``: the loop each resonator sees, ``G / (1 + G K_rest)`` at its frequency (K
    without it), on the design model: the phase-compensation rule's ``T`` (Yepes et al., IEEE
    Trans. Power Electron. 25:1692, 2010)."""
    G_h = AxisModel.of(model, Ts, 0).loop_frf(harmonics) if harmonics.size else np.zeros(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        Phi_h = basis.response(harmonics)  # each resonator's own columns are infinite at its frequency

    def harm_T(theta: np.ndarray) -> np.ndarray:
        out = np.empty(harmonics.size, complex)
        for k in range(harmonics.size):
            mask = np.ones(basis.n, bool)
            mask[2 + 2 * k: 4 + 2 * k] = False
            K = Phi_h[k, mask] @ theta[mask]
            out[k] = G_h[k] / (1 + G_h[k] * K)
        return out

    return harm_T


def build_problem(model: ModalModel, Ts: float, auto: AutoSettings, harmonics: np.ndarray, lobe: float,
                  f_lo: float) -> Problem:
    """The :class:`Problem` of a design with resonators at ``harmonics`` (none: the per-rate base).

    Parameters
    ----------
    model : the design model as the loop sees it.
    Ts : the period.
    auto : the resolved ``controller.auto`` (bounds and the family).
    harmonics : the resonators' frequencies (Hz).
    lobe : ``1 / T_scan``: the width of a harmonic's line.
    f_lo : the lowest frequency of the grids.
    """
    G0 = float(model.static_gain()[0, 0])
    f1 = first_mode_hz(model)
    B = Basis(Ts, G0, f1, [(float(h), 0.0) for h in harmonics] + shaping_poles(f1, Ts))
    span = auto.stability_range + 0.02
    f = frequency_grid(model, Ts, harmonics, lobe, span, 80, 21, 5, f_lo)
    f_fine = frequency_grid(model, Ts, harmonics, lobe, span, 2500, 161, 30, f_lo)
    u, g, sr = auto.uncertainty, auto.gain_uncertainty, auto.stability_range
    # the LP's rows: the static gain's upper end (the larger loop gain); the fine grid checks both
    # ends: a 0.5 % gain moves |S| by 0.5 % |T|, inside the LP's margin where |T| < 6
    perf = [scaled_model(model, d, g) for d in (-u, 0.0, u)]
    stab = [scaled_model(model, d, g) for d in (-sr, sr)]
    perf_all = [scaled_model(model, d, gg) for d in (-u, 0.0, u) for gg in (-g, g)]
    stab_all = [scaled_model(model, d, gg) for d in (-sr, sr) for gg in (-g, g)]

    def plants(models, ff):
        return [S.loop_frf(ff) for S in axis_models(models, Ts)]

    P = Problem(B, f, B.response(f), plants(perf, f), plants(stab, f), np.zeros(f.size), f_fine,
                B.response(f_fine), plants(perf_all, f_fine), plants(stab_all, f_fine), stab, perf,
                auto.ms_max, auto.k_max, 2 + 2 * np.arange(harmonics.size))
    P.plants_perf = lambda ff: plants(perf, ff)
    P.plants_stab = lambda ff: plants(stab, ff)
    P.harm_T = _resonator_loops(B, model, Ts, harmonics)
    P.G0_loop = float(AxisModel.of(model, Ts, 0).loop_frf(np.array([1e-3])).real[0])
    return P


def base_weights(P: Problem) -> np.ndarray:
    """The per-rate base's cost: where model errors put their disturbance (0.3–1.6 f1), and below."""
    f1 = P.basis.f1
    w = np.where((P.f >= 0.3 * f1) & (P.f <= 1.6 * f1), 1.0, 0.0) + np.where(P.f < 0.3 * f1, 0.2, 0.0)
    w *= np.gradient(np.log(P.f))
    w[np.argsort(-w)[MAX_ACTIVE:]] = 0.0
    return w / w.sum()
