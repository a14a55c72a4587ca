"""The gate on what identification writes: the fit against the measured noise, and its intervals.

A fitted model is accepted when

- its **misfit** against the FRF's own measured noise, ``sqrt(mean |H - Ĥ|² / σ_H²)`` over every
  entry of every bin (:func:`scanctl.identify.fit.misfit`), is at most ``MISFIT_MAX``: 1 is a fit
  at the noise (≈ 1.1 with the σ of four periods, whose running median is a little low), and a
  model that misses a mode or fits the wrong one sits far above it (the fit it replaced read
  10-1000 on tubes 10 % off its start);
- the 95 % **confidence intervals** of the first pair's frequencies and of the static gains are
  within ``F_CI_MAX`` and ``GAIN_CI_MAX`` (a fifth of what planning on the model can bear:
  0.1 % and 1 %). Too wide with a fit at the noise: the FRF's signal-to-noise ratio is too low,
  and more excitation (``--amplitude``, up to the amplifier's range and slew) or more periods
  (the intervals narrow as ``1 / √P``) is the remedy.

The model's ``meta`` keeps the verdict (:func:`stamp`), and the relative half-widths of its
uncertainty set, ``meta["uncertainty"]`` (:func:`uncertainty`), that the auto design is robust to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanctl.identify.fit import ModalFit
from scanctl.identify.frf import Frf

__all__ = ["MISFIT_MAX", "F_CI_MAX", "GAIN_CI_MAX", "Verdict", "snr", "validate", "uncertainty", "stamp"]

MISFIT_MAX = 2.0
F_CI_MAX = 2e-4
GAIN_CI_MAX = 2e-3
CI_FACTOR = 3.0  # the uncertainty set: this many 95 % half-widths ...
FREQ_FLOOR = 0.02  # ... and at least these (a tube's modes and gain drift with temperature, a
GAIN_FLOOR = 0.005  # remounted sample, the amplifier: the family the shipped auto design covered)


@dataclass(frozen=True)
class Verdict:
    """Whether the model may be written, and why not."""

    ok: bool
    misfit: float
    snr: float
    f_ci_rel: list[float]
    gain_ci_rel: list[float]
    reasons: list[str] = field(default_factory=list)
    remedy: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "misfit": self.misfit, "snr": self.snr, "f_ci_rel": self.f_ci_rel,
                "gain_ci_rel": self.gain_ci_rel, "reasons": self.reasons, "remedy": self.remedy}


def snr(frf: Frf, f1_hz: float) -> float:
    """The FRF's own signal-to-noise ratio: the median of ``|H_jj| / σ_jj`` of the direct terms
    on the bins below half the first mode (what the static gain is measured from); inf without
    a measured noise."""
    if frf.sigma is None:
        return float("inf")
    low = frf.f_hz <= 0.5 * f1_hz
    if not np.any(low):
        low = frf.f_hz <= frf.f_hz[min(10, frf.f_hz.size - 1)]
    r = [np.abs(frf.H[low, j, j]) / np.maximum(frf.sigma[low, j, j], 1e-300) for j in range(2)]
    return float(np.median(np.concatenate(r)))


def validate(fit: ModalFit, frf: Frf, amplitude_v: float, max_amplitude_v: float) -> Verdict:
    """The verdict on ``fit`` of ``frf`` measured with ``amplitude_v`` (commanded V per bin);
    ``max_amplitude_v`` is the most the amplifier's range and slew allow (the remedy named)."""
    f_ci = np.asarray(fit.f_ci_rel if fit.f_ci_rel is not None else [np.nan], float)
    g_ci = np.asarray(fit.gain_ci_rel if fit.gain_ci_rel is not None else [np.nan] * 2, float)
    first = float(np.max(f_ci[:2]))
    reasons = []
    if not fit.misfit <= MISFIT_MAX:
        reasons.append(f"the fit misses the measurement by {fit.misfit:.2f} x its noise (at most "
                       f"{MISFIT_MAX:g}): a mode the model does not hold, or an unsettled response")
    if not first <= F_CI_MAX:
        reasons.append(f"the first mode's frequency is known to ±{100 * first:.3g} % only (at most "
                       f"±{100 * F_CI_MAX:g} %)")
    if not float(np.max(g_ci)) <= GAIN_CI_MAX:
        reasons.append(f"the static gains are known to ±{100 * float(np.max(g_ci)):.3g} % only (at most "
                       f"±{100 * GAIN_CI_MAX:g} %)")
    s = snr(frf, float(fit.model.f_hz[0]))
    remedy = ""
    if reasons:
        if amplitude_v < 0.5 * max_amplitude_v:
            remedy = (f"the FRF's signal-to-noise ratio is {s:.3g} below the first mode: raise the "
                      f"excitation, --amplitude up to {max_amplitude_v:.3g} V (now {amplitude_v:.3g} V)")
        else:
            remedy = ("the excitation is near the amplifier's limit: more --periods (the noise falls "
                      "as 1/sqrt(periods)), more --settle-periods for a lightly damped tube, or a "
                      "quieter sensor")
    return Verdict(not reasons, float(fit.misfit), s, f_ci.tolist(), g_ci.tolist(), reasons, remedy)


def uncertainty(fit: ModalFit) -> dict[str, Any]:
    """``{"frequency", "gain", "source": "identified"}``: the relative half-widths of the model's
    uncertainty set. ``frequency`` is ``CI_FACTOR`` × the wider 95 % confidence half-width of the
    first pair's frequencies (relative), ``gain`` the same of the static gains, each at least its floor
    (``FREQ_FLOOR``, ``GAIN_FLOOR``): the intervals say what the measurement knows, the floor
    what a tube drifts by after it."""
    f_ci = np.nan_to_num(np.asarray([0.0] if fit.f_ci_rel is None else fit.f_ci_rel, float), nan=1.0)
    g_ci = np.nan_to_num(np.asarray([0.0] if fit.gain_ci_rel is None else fit.gain_ci_rel, float), nan=1.0)
    return {"frequency": float(max(CI_FACTOR * f_ci[:2].max(), FREQ_FLOOR)),
            "gain": float(max(CI_FACTOR * g_ci.max(), GAIN_FLOOR)), "source": "identified"}


def stamp(meta: dict[str, Any], verdict: Verdict, fit: ModalFit, forced: bool = False) -> None:
    """Store the verdict, the intervals and the uncertainty set in a model's ``meta``."""
    meta["validation"] = verdict.as_dict()
    meta["misfit"] = verdict.misfit
    meta["uncertainty"] = uncertainty(fit)
    if forced:
        meta["forced"] = True
