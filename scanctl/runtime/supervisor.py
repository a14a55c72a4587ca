"""The loop's supervisor: every tick, is this still the loop the design predicted?

The loop check (:mod:`scanctl.feedback.stability`) only sees the design model; a tube 10 % away
from it may be unstable under the same controller. The supervisor watches what the loop does and
stops it (a fault, the stop ramp) when it is no longer what the design predicted for this job:

- **growing oscillation** (``unstable``): the running RMS of ``u_fb`` above the raster's band
  (second-order high-pass at :func:`scanctl.feedback.envelope.band_corner_hz`, exponential
  window of 0.5 ms) beyond ``MARGIN`` × the predicted one at this tick plus ``MARGIN`` × the
  sensor noise's;
- **feedback command out of its envelope** (``unstable``): ``|u_fb|`` beyond ``MARGIN`` × the
  predicted one for ``PEAK_TICKS_S`` in a row;
- **sustained clamping** (``unstable``): with feedback, the amplifier's limit hit on more than
  ``CLAMP_FRACTION`` of a running ``CLAMP_WINDOW_S`` window (a loop that sits at the rail is not
  tracking, whatever the reason);
- **sensor over-range** (``over-range``, in every mode): a reading at the ADC's full scale: the
  sensor no longer sees the tube, the error it reports is a lower bound, and a loop closed on it
  is blind.

The predictions (:func:`scanctl.feedback.envelope.predict_envelope`) come from the design model
and the uncertainty set the controller was designed for, never from the plant. The margins are
the method's constants: on the shipped SIL tube (1.6 % softer than its design model, coupling at
−30 dB) the healthy loop's worst measure is 0.54 of its prediction; a loop 5.4 % away that is
unstable reaches 23–55 of it. ``MARGIN = 3`` sits between with room either side.

Everything is allocated when the supervisor is made; :meth:`Supervisor.tick` does float
arithmetic on lists and attributes only.
"""

from __future__ import annotations

import math

import numpy as np

from scanctl.feedback.envelope import Envelope, highpass

__all__ = ["MARGIN", "PEAK_TICKS_S", "CLAMP_WINDOW_S", "CLAMP_FRACTION", "Supervised", "Supervisor"]

MARGIN = 3.0  # x the predicted envelope (see the module docstring)
PEAK_TICKS_S = 0.2e-3  # |u_fb| beyond its bound this long in a row
CLAMP_WINDOW_S = 1e-3  # the running window of the clamping rule
CLAMP_FRACTION = 0.2  # of it at the limit (a tenth of a 1 ms window is 0.1 ms at the rail)


class Supervised(Exception):
    """The supervisor stopped the loop: ``rule`` (``unstable`` | ``over-range``), the axis, the tick."""

    def __init__(self, rule: str, axis: str, tick: int, message: str):
        super().__init__(message)
        self.rule, self.axis, self.tick = rule, axis, tick


class Supervisor:
    """Per-tick checks of one run (see the module docstring).

    Parameters
    ----------
    Ts : the period.
    full_scale_m : the sensor's full scale per axis (m), ``None``: no over-range check.
    envelope : the design's predicted envelope of this run's tables, ``None`` without feedback.
    limit_v : the commanded range (for the message).
    """

    __slots__ = ("Ts", "fs", "full_scale_m", "env", "limit_v", "feedback", "b0", "b1", "b2", "a1", "a2", "aw",
                 "_band2", "_peak", "_n", "peak_ticks", "ac", "clamp_limit", "sx1", "sx2", "sy1", "sy2", "mx",
                 "my", "px", "py", "cx", "cy", "fired", "_rec")

    def __init__(self, Ts: float, full_scale_m: tuple[float, float] | None, envelope: Envelope | None = None,
                 limit_v: float = 0.0):
        self.Ts = float(Ts)
        self.fs = (math.inf, math.inf) if full_scale_m is None else tuple(float(v) * (1 - 1e-9)
                                                                             for v in full_scale_m)
        self.full_scale_m = full_scale_m
        self.env = envelope
        self.limit_v = float(limit_v)
        self.feedback = envelope is not None
        if envelope is not None:
            b, a = highpass(envelope.band_hz, Ts)
            self.b0, self.b1, self.b2 = (float(v) for v in b)
            self.a1, self.a2 = float(a[1]), float(a[2])
            self.aw = math.exp(-Ts / envelope.window_s)
            nb, npk = np.array(envelope.noise_band_rms_v), np.array(envelope.noise_peak_v)
            # squared band bounds (the running mean square is compared, no sqrt per tick)
            self._band2 = ((MARGIN * (envelope.band_t + nb)) ** 2).tolist()
            self._peak = (MARGIN * (envelope.peak_t + npk)).tolist()
            self._n = len(self._peak)
        self.peak_ticks = max(1, int(round(PEAK_TICKS_S / Ts)))
        self.ac = math.exp(-Ts / CLAMP_WINDOW_S)
        self.clamp_limit = CLAMP_FRACTION / (1.0 - self.ac)
        self._rec = None
        self.reset()

    def reset(self) -> None:
        self.sx1 = self.sx2 = self.sy1 = self.sy2 = 0.0  # the high-passes' states
        self.mx = self.my = 0.0  # running mean squares
        self.px = self.py = 0  # ticks in a row beyond the peak bound
        self.cx = self.cy = 0.0  # running clamped ticks
        self.fired: Supervised | None = None

    def tick(self, n: int, wx: float, wy: float, bx: float, by: float, cx: bool, cy: bool) -> None:
        """Check tick ``n``: the readings, the feedback command applied, whether each axis was clamped.
        Raises :class:`Supervised` when a rule fires."""
        if wx >= self.fs[0] or wx <= -self.fs[0] or wy >= self.fs[1] or wy <= -self.fs[1]:
            self._over_range(n, wx, wy)
        if not self.feedback:
            return
        # the band: u_fb through the high-pass (transposed direct form II), its running mean square
        yx = self.b0 * bx + self.sx1
        self.sx1 = self.b1 * bx - self.a1 * yx + self.sx2
        self.sx2 = self.b2 * bx - self.a2 * yx
        yy = self.b0 * by + self.sy1
        self.sy1 = self.b1 * by - self.a1 * yy + self.sy2
        self.sy2 = self.b2 * by - self.a2 * yy
        aw = self.aw
        self.mx = aw * self.mx + (1.0 - aw) * yx * yx
        self.my = aw * self.my + (1.0 - aw) * yy * yy
        i = n if n < self._n else self._n - 1
        b2 = self._band2[i]
        if self.mx > b2[0]:
            self._oscillation(n, 0)
        if self.my > b2[1]:
            self._oscillation(n, 1)
        pk = self._peak[i]
        self.px = self.px + 1 if (bx > pk[0] or -bx > pk[0]) else 0
        self.py = self.py + 1 if (by > pk[1] or -by > pk[1]) else 0
        if self.px >= self.peak_ticks:
            self._peak_out(n, 0, bx)
        if self.py >= self.peak_ticks:
            self._peak_out(n, 1, by)
        self.cx = self.ac * self.cx + (1.0 if cx else 0.0)
        self.cy = self.ac * self.cy + (1.0 if cy else 0.0)
        if self.cx > self.clamp_limit:
            self._clamping(n, 0)
        if self.cy > self.clamp_limit:
            self._clamping(n, 1)

    # ----- the messages (off the hot path: each ends the run) --------------------------------

    def _fire(self, rule: str, axis: int, n: int, msg: str) -> None:
        self.fired = Supervised(rule, "xy"[axis], n, msg)
        raise self.fired

    def _over_range(self, n: int, wx: float, wy: float) -> None:
        ax = 0 if abs(wx) >= self.fs[0] else 1
        self._fire("over-range", ax, n, (
            f"sensor over-range: {'xy'[ax]} read {(wx, wy)[ax] * 1e6:.2f} µm, the ADC's full scale "
            f"±{self.full_scale_m[ax] * 1e6:g} µm, at {n * self.Ts * 1e3:.3f} ms: the sensor no longer "
            f"sees the tube, the error it measures is a lower bound"))

    def bind(self, u_fb: np.ndarray) -> None:
        """The loop's recording of ``u_fb`` (N, 2): the frequency of an oscillation is read from it
        when a rule fires."""
        self._rec = u_fb

    def _frequency(self, n: int, ax: int) -> float:
        """The strongest frequency of the high-passed ``u_fb`` in the last 2 ms of the recording."""
        rec = self._rec
        if rec is None:
            return float("nan")
        from scipy.signal import lfilter

        m = max(8, int(round(2e-3 / self.Ts)))
        b, a = [self.b0, self.b1, self.b2], [1.0, self.a1, self.a2]
        seg = lfilter(b, a, rec[max(0, n + 1 - 2 * m): n + 1, ax])
        seg = seg[-m:]  # the filter's own start left out
        f = np.fft.rfftfreq(4 * seg.size, self.Ts)
        P = np.abs(np.fft.rfft(seg * np.hanning(seg.size), 4 * seg.size))
        P[f < self.env.band_hz] = 0.0
        return float(f[np.argmax(P)])

    def _oscillation(self, n: int, ax: int) -> None:
        f = self._frequency(n, ax)
        rms = math.sqrt((self.mx, self.my)[ax])
        pred = self.env.band_t[min(n, self._n - 1), ax] + self.env.noise_band_rms_v[ax]
        self._fire("unstable", ax, n, (
            f"unstable: growing oscillation at {f / 1e3:.1f} kHz on {'xy'[ax]} (u_fb {rms:.2f} V RMS above "
            f"{self.env.band_hz / 1e3:.2f} kHz, predicted <= {pred:.2f} V) at {n * self.Ts * 1e3:.3f} ms"))

    def _peak_out(self, n: int, ax: int, v: float) -> None:
        pred = self.env.peak_t[min(n, self._n - 1), ax] + self.env.noise_peak_v[ax]
        self._fire("unstable", ax, n, (
            f"unstable: feedback command out of its envelope on {'xy'[ax]} (u_fb {abs(v):.2f} V, predicted "
            f"<= {pred:.2f} V) at {n * self.Ts * 1e3:.3f} ms"))

    def _clamping(self, n: int, ax: int) -> None:
        self._fire("unstable", ax, n, (
            f"unstable: the {'xy'[ax]} command sat at the ±{self.limit_v:g} V limit over "
            f"{CLAMP_FRACTION:.0%} of {CLAMP_WINDOW_S * 1e3:g} ms with the loop closed, at "
            f"{n * self.Ts * 1e3:.3f} ms"))
