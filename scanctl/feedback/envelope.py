"""What a closed loop is predicted to do on a job: the feedback command's envelope, per axis.

The loop supervisor (:mod:`scanctl.runtime.supervisor`) holds a run to these predictions; they
come from the design model and its uncertainty set alone, never from the plant.

The loop is linear and starts at rest, so with the one-sample delay its feedback command is

``U_fb = z^-1 K S E0``,  ``S = 1 / (1 + G z^-1 K)``,  ``E0 = R - G U_ff``

(``R`` the reference the loop tracks, ``U_ff`` the feedforward it plays; paper Fig. 3), computed
by FFT with the job zero-padded past its end, on every corner of the set (each mode frequency
``× (1 ± freq_rel)``, the static gain ``× (1 ± gain_rel)``, and the design model itself). Three
allowances are added that a linear design model cannot know, each stated: an x–y coupling of up
to ``coupling`` (the other axis's reference leaking in, the test tube's is −30 dB, −20 dB is
allowed for), the sensor noise, white at ``noise_m`` RMS through ``z^-1 K S``, and, for
``|u_fb|`` alone, a static gain off by ``NONLINEAR_GAIN`` (a PZT's hysteresis, which the loop
removes at the raster's own frequencies).

Two measures per axis, the ones the supervisor computes tick by tick:

- ``peak_v``: the largest ``|u_fb|`` (the nonlinear gain allowance included);
- ``band_rms_v``: the largest running RMS (exponential window ``window_s``) of ``u_fb`` through
  the second-order Butterworth high-pass at ``band_hz``: the energy above the raster's own
  content, where a loop that is losing its stability rings (an oscillation there, not a
  tracking correction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d

from plant_sim.modal import ModalModel
from scanctl.config.controller import ControllerSettings

__all__ = ["COUPLING", "NONLINEAR_GAIN", "Envelope", "highpass", "band_corner_hz", "running_rms",
           "predict_envelope"]

COUPLING = 0.1  # x-y coupling allowed for (-20 dB): the test tube's is -30 dB (tube-test.yaml)
# a linear model's static gain off by this much for |u_fb|: a PZT's hysteresis spans 10-15 % of
# its range open loop and creep adds a few per cent (the feedback removes both: a gain error at
# the raster's frequencies), on top of an FE model's own static-gain spread (piezo coefficients
# vary 10-20 % between batches). 15 % alone tripped a healthy 2-line raster on the hysteretic tube
# with a linear design model, the first day of every lab's tube.
NONLINEAR_GAIN = 0.3
PAD_S = 0.05  # zero padding past the job: the loop's slowest designed pole (1 Hz) is not in u_fb's peak


@dataclass(frozen=True)
class Envelope:
    """The predicted feedback command of one job, per axis ``(x, y)`` (V)."""

    peak_t: np.ndarray  # (N, 2) |u_fb| at each tick, the worst of the set, coupling allowance included
    band_t: np.ndarray  # (N, 2) the running RMS of the high-passed u_fb at each tick, likewise
    noise_peak_v: tuple[float, float]  # the sensor noise's |u_fb|, 4.5 sigma
    noise_band_rms_v: tuple[float, float]  # the sensor noise's high-passed RMS
    band_hz: float
    window_s: float

    @property
    def peak_v(self) -> tuple[float, float]:
        return tuple(float(v) for v in self.peak_t.max(axis=0, initial=0.0))

    @property
    def band_rms_v(self) -> tuple[float, float]:
        return tuple(float(v) for v in self.band_t.max(axis=0, initial=0.0))


def highpass(band_hz: float, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """``(b, a)`` of the second-order Butterworth high-pass at ``band_hz`` (bilinear, prewarped)."""
    from scipy.signal import butter  # scipy.signal costs 0.8 s to import: only when a run needs it

    b, a = butter(2, band_hz, "highpass", fs=1.0 / Ts)
    return np.asarray(b, float), np.asarray(a, float)


def band_corner_hz(model: ModalModel, s: ControllerSettings, Ts: float) -> float:
    """The high-pass corner: above the raster's corrections (1.2x the highest resonator), near
    the first mode's lower edge (0.8 f1) at least, below 0.3 of the rate."""
    xm = model.modes_of("x")
    f1 = float(model.f_hz[xm[0]]) if xm.size else float(model.f_hz[0])
    res = [t.freq_hz for t in s.terms if t.zeta == 0]
    return float(min(max(0.8 * f1, 1.2 * max(res, default=0.0)), 0.3 / Ts))


def running_rms(x: np.ndarray, Ts: float, window_s: float) -> np.ndarray:
    """``sqrt(m[n])``, ``m[n] = a m[n-1] + (1 - a) x[n]^2``, ``a = exp(-Ts / window_s)``, per column."""
    from scipy.signal import lfilter

    a = float(np.exp(-Ts / window_s))
    return np.sqrt(lfilter([1.0 - a], [1.0, -a], x * x, axis=0))


def _corners(freq_rel: float, gain_rel: float) -> list[tuple[float, float, bool]]:
    """``(d, g, in the set)``: the set's corners, and the nonlinear gain allowance's (peak only)."""
    gp = max(gain_rel, NONLINEAR_GAIN)
    gains = sorted({-gp, -gain_rel, 0.0, gain_rel, gp})
    return [(d, g, abs(g) <= gain_rel) for d in (-freq_rel, 0.0, freq_rel) for g in gains]


def predict_envelope(model: ModalModel, s: ControllerSettings, Ts: float, u_ff: np.ndarray, ref: np.ndarray,
                     freq_rel: float, gain_rel: float, noise_m: float, window_s: float = 0.5e-3,
                     band_hz: float | None = None, coupling: float = COUPLING, slack_s: float = 1e-3
                     ) -> Envelope:
    """The predicted :class:`Envelope` of the loop ``s`` playing ``(u_ff, ref)`` on ``model``.

    Parameters
    ----------
    model : the design model as the loop sees it (``with_input_gain(dac.amp_gain)``).
    s : the controller that runs (fixed gains or the job's design).
    Ts : the period.
    u_ff, ref : (N, 2) what the loop plays and tracks.
    freq_rel, gain_rel : the uncertainty set's relative half-widths.
    noise_m : the sensor noise, RMS per sample (the ADC's LSB / sqrt(12) included by the caller).
    window_s : the running RMS's time constant.
    band_hz : the high-pass corner (default :func:`band_corner_hz`).
    coupling : the x-y coupling allowed for.
    slack_s : each tick's bound is the largest prediction within this time of it.
    """
    from scipy.signal import lfilter

    from scanctl.feedback.auto.family import AxisModel, scaled_model
    from scanctl.feedback.auto.predict import response_fast

    band_hz = band_corner_hz(model, s, Ts) if band_hz is None else float(band_hz)
    N = u_ff.shape[0]
    nfft = 1 << int(np.ceil(np.log2(N + PAD_S / Ts)))
    fr = np.fft.rfftfreq(nfft, Ts)
    fr[0] = 1e-3 * fr[1]  # the integrator's pole: S = 0 there, K S finite
    zi = np.exp(-2j * np.pi * fr * Ts)
    K = response_fast(s, Ts, fr)
    K = np.where(np.abs(K) < 1e299, K, 1e12)  # on a resonator's pole: K S -> 1 / G
    b, a = highpass(band_hz, Ts)
    U = [np.fft.rfft(u_ff[:, ax], nfft) for ax in range(2)]
    R = [np.fft.rfft(ref[:, ax], nfft) for ax in range(2)]
    C = [np.fft.rfft(ref[:, 1 - ax] - ref[:, 1 - ax].mean(), nfft) for ax in range(2)]
    Hb = np.abs(np.fft.rfft(_impulse(b, a, nfft)))
    peak, band = np.zeros((N, 2)), np.zeros((N, 2))
    noise_pk, noise_band = np.zeros(2), np.zeros(2)
    for d, g, in_set in _corners(freq_rel, gain_rel):
        m = scaled_model(model, d, g)
        for ax in range(2):
            L = AxisModel.of(m, Ts, ax).loop_frf(None, zi)  # G z^-1
            KS = zi * K / (1.0 + L * K)
            E0 = R[ax] - L / zi * U[ax]
            ufb = np.fft.irfft(KS * E0, nfft)[:N] + coupling * np.abs(np.fft.irfft(KS * C[ax], nfft)[:N])
            np.maximum(peak[:, ax], np.abs(ufb), out=peak[:, ax])
            if not in_set:
                continue
            np.maximum(band[:, ax], running_rms(lfilter(b, a, ufb), Ts, window_s), out=band[:, ax])
            # white noise of variance noise_m^2: the mean of |H|^2 over the bins is the variance gain
            g2 = np.abs(KS) ** 2
            noise_pk[ax] = max(noise_pk[ax], 4.5 * noise_m * float(np.sqrt(np.mean(g2))))
            noise_band[ax] = max(noise_band[ax], noise_m * float(np.sqrt(np.mean(g2 * Hb**2))))
    # the run's timing is the plan's to within the loop's phase lag: each bound holds over +-slack_s
    size = 2 * int(round(slack_s / Ts)) + 1
    peak, band = (maximum_filter1d(v, size, axis=0, mode="nearest") for v in (peak, band))
    return Envelope(peak, band, tuple(map(float, noise_pk)),
                    tuple(map(float, noise_band)), band_hz, float(window_s))


def _impulse(b: np.ndarray, a: np.ndarray, n: int) -> np.ndarray:
    from scipy.signal import lfilter

    x = np.zeros(n)
    x[0] = 1.0
    return lfilter(b, a, x)
