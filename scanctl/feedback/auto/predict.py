"""What a controller leaves of a job's error on the design model's family (the closed-loop check).

The closed loop is linear and starts at rest, so its error is ``e = S_i e0`` with
``S_i = 1 / (1 + G_i z^-1 K)`` on each family member ``G_i`` (paper §4, Fig. 3): computed by FFT
over :class:`.channels.ErrorChannels`, with the tail padded past the job, and measured as a run
measures it (the RMS over the active samples, against the desired raster).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant_sim.modal import ModalModel
from scanctl.config.controller import AutoSettings, ControllerSettings
from scanctl.feedback.auto.channels import ErrorChannels
from scanctl.feedback.auto.method import PAD_S
from scanctl.feedback.uncertainty import resolve_auto

__all__ = ["predict", "predict_channels", "response_fast"]


def predict(model: ModalModel, s: ControllerSettings, Ts: float, table: Any, mode: str = "2dof",
            auto: AutoSettings | None = None) -> dict[str, dict[str, float]]:
    """The worst fraction of the error the loop leaves, per axis, on the design model's family
    (over the active samples, against the desired raster, as the run measures it): ``family``
    (every mode frequency ±uncertainty, static gain ±gain_uncertainty) and ``coupling`` (the
    other axis's raster leaking in, whatever its size). The closed loop is linear and starts at
    rest, so its error is ``S_i`` applied to the error without feedback: computed by FFT, with the
    tail padded past the job.

    Parameters
    ----------
    model : the design model as the loop sees it.
    s : the controller.
    Ts : the period.
    table : the job's table.
    mode : ``2dof`` or ``feedback``.
    auto : the uncertainties (default: ``AutoSettings()``; those left open are the model's,
        :func:`scanctl.feedback.uncertainty.resolve_auto`).
    """
    auto = resolve_auto(auto or AutoSettings(), model)
    return predict_channels(ErrorChannels.of(model, Ts, table, mode, auto, PAD_S), s, Ts)


def _rms_ratio(e0: np.ndarray, e: np.ndarray, act: np.ndarray) -> float | None:
    """``rms(e) / rms(e0)`` over the active samples; ``None`` when ``e0`` is zero there."""
    r0 = np.sqrt(np.mean(e0[act] ** 2))
    return float(np.sqrt(np.mean(e[act] ** 2)) / r0) if r0 > 0 else None


def predict_channels(ch: ErrorChannels, s: ControllerSettings, Ts: float) -> dict[str, dict[str, float]]:
    """:func:`predict` on channels already computed (the design has them)."""
    K = response_fast(s, Ts, ch.fr)
    act, N = ch.active, ch.N
    worst = {"family": {"x": 0.0, "y": 0.0}, "coupling": {"x": 0.0, "y": 0.0}}
    for k in range(len(ch.corners)):
        for ax, name in enumerate("xy"):
            S = 1 / (1 + ch.loops[2 * k + ax] * K)
            E0 = ch.family[2 * k + ax]
            e0 = np.fft.irfft(E0, ch.nfft)[:N] + ch.offset[:, ax]
            e = np.fft.irfft(S * E0, ch.nfft)[:N] + ch.offset[:, ax]
            q = _rms_ratio(e0, e, act)
            if q is not None:
                worst["family"][name] = max(worst["family"][name], q)
            if k == 0:
                c0 = np.fft.irfft(ch.coupling[ax], ch.nfft)[:N]
                c = np.fft.irfft(S * ch.coupling[ax], ch.nfft)[:N]
                q = _rms_ratio(c0, c, act)
                worst["coupling"][name] = 0.0 if q is None else q
    return worst


def response_fast(s: ControllerSettings, Ts: float, f: np.ndarray) -> np.ndarray:
    """``K(e^{j w Ts})`` of a PI + terms controller (no damping loop), term by term, in place
    (:func:`scanctl.feedback.tuning.controller_response` otherwise); ``1e300`` on a pole."""
    from scanctl.feedback.tuning import controller_response

    if s.damping != "none" or s.notch.freq_hz > 0:
        return controller_response(s, Ts, f)
    zi = np.exp(-2j * np.pi * f * Ts)
    with np.errstate(divide="ignore", invalid="ignore"):
        K = 1.0 - zi
        np.divide(s.ki * Ts, K, out=K)  # ki Ts z / (z - 1)
        K += s.kp
        for t in s.terms:
            w = 2 * np.pi * t.freq_hz
            p = np.exp(w * (-t.zeta + 1j * np.sqrt(1 - t.zeta**2)) * Ts)
            c = t.residue * Ts
            for pp, cc in ((p, c), (np.conj(p), np.conj(c))):  # c z / (z - p) = c / (1 - p z^-1)
                den = 1.0 - pp * zi
                np.divide(cc, den, out=den)
                K += den
    return np.where(np.isfinite(K), K, 1e300)  # on a pole: S = 0
