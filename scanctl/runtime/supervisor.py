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

The envelope is the loop's **when it keeps its period**. A real-time tick later than a period
(one the overrun policy counts) holds the previous command that much longer: on a fast ramp of
the table a kick the design never predicted (one 66 µs stall at 20 kHz: 3× the band's
prediction, measured, and gone within a few windows). So for ``LATE_HOLD_WINDOWS`` windows after
such a tick the two envelope rules hold their verdict (their filters run on); the overrun policy
judges the timing, and the clamping and over-range rules never pause. A loop still beyond its
envelope when the hold ends is stopped, unless its band's running mean square fell over the
hold's last window on every axis beyond it: a stable loop's kick decays (a lightly damped mode
rings for longer than the hold: a 5 kHz one at ζ = 0.01 for 3 ms), a growing oscillation does not.
Then the hold goes on a window at a time while it keeps falling, up to ``LATE_HOLD_MAX_WINDOWS``
after the late tick.

The predictions (:func:`scanctl.feedback.envelope.predict_envelope`) come from the design model
and the uncertainty set the controller was designed for, never from the plant. The margins are
the method's constants: on the shipped SIL tube (1.6 % softer than its design model, coupling at
−30 dB) the healthy loop's worst measure is 0.54 of its prediction; a loop 5.4 % away that is
unstable reaches 23–55 of it. ``MARGIN = 3`` sits between with room either side.

Everything is allocated when the supervisor is made; the per-tick check is compiled
(:func:`check`, on the arrays :class:`Supervisor` holds): the compiled loop
(:mod:`scanctl.runtime.kernel`) calls it between ticks, :meth:`Supervisor.tick` is the same call from
Python. Only a rule that fires comes back to Python, for its message.
"""

from __future__ import annotations

import math

import numpy as np

from plant_sim.jit import njit
from scanctl.feedback.envelope import Envelope, highpass

__all__ = ["MARGIN", "PEAK_TICKS_S", "CLAMP_WINDOW_S", "CLAMP_FRACTION", "LATE_HOLD_WINDOWS",
           "LATE_HOLD_MAX_WINDOWS", "HOLD",
           "Supervised", "check", "late", "Supervisor"]

MARGIN = 3.0  # x the predicted envelope (see the module docstring)
PEAK_TICKS_S = 0.2e-3  # |u_fb| beyond its bound this long in a row
CLAMP_WINDOW_S = 1e-3  # the running window of the clamping rule
CLAMP_FRACTION = 0.2  # of it at the limit (a tenth of a 1 ms window is 0.1 ms at the rail)
LATE_HOLD_WINDOWS = 4.0  # after a late tick the envelope rules wait this many windows (e^-4: 2 % left)
LATE_HOLD_MAX_WINDOWS = 20.0  # ... and, while the band's excess keeps falling, at most this many


class Supervised(Exception):
    """The supervisor stopped the loop: ``rule`` (``unstable`` | ``over-range``), the axis, the tick."""

    def __init__(self, rule: str, axis: str, tick: int, message: str):
        super().__init__(message)
        self.rule, self.axis, self.tick = rule, axis, tick


# the state array: high-pass states, running mean squares, ticks beyond the peak, running clamps,
# the tick until which the envelope rules hold (a late tick's kick), the mean squares a window
# before that, and the tick the hold may last until at most
_STATE = ("sx1", "sx2", "sy1", "sy2", "mx", "my", "px", "py", "cx", "cy", "hold", "refx", "refy", "until")
HOLD, REF_X, REF_Y, UNTIL = 10, 11, 12, 13
# what check() returns: 0 nothing fired; else the rule and its axis
OVER_RANGE, OSCILLATION, PEAK, CLAMPING = 1, 2, 4, 6  # + axis (0: x, 1: y) for the last three


@njit
def check(par: np.ndarray, st: np.ndarray, band2: np.ndarray, peak: np.ndarray, n: int, wx: float, wy: float,
          bx: float, by: float, cx: bool, cy: bool) -> int:
    """One tick of the supervisor (module docstring), compiled; returns the rule that fired (0: none).

    ``par = [fs_x, fs_y, b0, b1, b2, a1, a2, aw, peak_ticks, ac, clamp_limit, feedback, hold_ticks,
    window_ticks, max_hold_ticks]``, ``st`` the state (``_STATE``), ``band2`` and ``peak`` (T, 2) the
    squared band and the peak bounds per tick.
    """
    if wx >= par[0] or wx <= -par[0] or wy >= par[1] or wy <= -par[1]:
        return OVER_RANGE
    if par[11] == 0.0:
        return 0
    b0, b1, b2, a1, a2 = par[2], par[3], par[4], par[5], par[6]
    # the band: u_fb through the high-pass (transposed direct form II), its running mean square
    yx = b0 * bx + st[0]
    st[0] = b1 * bx - a1 * yx + st[1]
    st[1] = b2 * bx - a2 * yx
    yy = b0 * by + st[2]
    st[2] = b1 * by - a1 * yy + st[3]
    st[3] = b2 * by - a2 * yy
    aw = par[7]
    st[4] = aw * st[4] + (1.0 - aw) * yx * yx
    st[5] = aw * st[5] + (1.0 - aw) * yy * yy
    T = band2.shape[0]
    i = n if n < T else T - 1
    judge = _judge(par, st, band2, n, i)
    if judge and st[4] > band2[i, 0]:
        return OSCILLATION
    if judge and st[5] > band2[i, 1]:
        return OSCILLATION + 1
    st[6] = st[6] + 1.0 if (bx > peak[i, 0] or -bx > peak[i, 0]) else 0.0
    st[7] = st[7] + 1.0 if (by > peak[i, 1] or -by > peak[i, 1]) else 0.0
    if judge and st[6] >= par[8]:
        return PEAK
    if judge and st[7] >= par[8]:
        return PEAK + 1
    ac = par[9]
    st[8] = ac * st[8] + (1.0 if cx else 0.0)
    st[9] = ac * st[9] + (1.0 if cy else 0.0)
    if st[8] > par[10]:
        return CLAMPING
    if st[9] > par[10]:
        return CLAMPING + 1
    return 0


@njit
def _judge(par: np.ndarray, st: np.ndarray, band2: np.ndarray, n: int, i: int) -> bool:
    """Whether the envelope rules judge tick ``n``: not within a late tick's hold, nor at its end with
    the band's excess falling (module docstring; a window on, while ``n`` is before ``st[UNTIL]``)."""
    end = st[HOLD]
    if n < end:
        if n == end - par[13]:  # a window before the hold ends: the mean squares to compare with then
            st[REF_X], st[REF_Y] = st[4], st[5]
        return False
    over_x, over_y = st[4] > band2[i, 0], st[5] > band2[i, 1]
    if n < st[UNTIL] and (over_x or over_y) and not (over_x and st[4] >= st[REF_X]) and not (
            over_y and st[5] >= st[REF_Y]):
        st[HOLD] = n + par[13]  # falling on every axis beyond its bound: a kick's ringing, a window more
        st[REF_X], st[REF_Y] = st[4], st[5]
        return False
    return True


@njit
def late(par: np.ndarray, st: np.ndarray, n: int) -> None:
    """Tick ``n`` came later than a period (real time): the envelope rules hold their verdict for
    the next ``par[12]`` ticks, and while the band's excess falls, up to ``par[14]`` (module
    docstring)."""
    st[HOLD] = n + par[12]
    st[UNTIL] = n + par[14]


def _state_property(k: int) -> property:
    return property(lambda self: float(self.st[k]), lambda self, v: self.st.__setitem__(k, v))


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
                 "_n", "peak_ticks", "ac", "clamp_limit", "st", "par", "band2", "peak",
                 "fired", "_rec", "__dict__")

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
            band2 = (MARGIN * (envelope.band_t + nb)) ** 2
            peak = MARGIN * (envelope.peak_t + npk)
            self._n = len(peak)
        self.peak_ticks = max(1, int(round(PEAK_TICKS_S / Ts)))
        self.ac = math.exp(-Ts / CLAMP_WINDOW_S)
        self.clamp_limit = CLAMP_FRACTION / (1.0 - self.ac)
        fb = self.feedback
        window = math.ceil(envelope.window_s / Ts) if fb else 0
        hold = math.ceil(LATE_HOLD_WINDOWS * envelope.window_s / Ts) if fb else 0
        longest = math.ceil(LATE_HOLD_MAX_WINDOWS * envelope.window_s / Ts) if fb else 0
        self.par = np.array([self.fs[0], self.fs[1], *((self.b0, self.b1, self.b2, self.a1, self.a2, self.aw)
                             if fb else (0.0,) * 6), self.peak_ticks, self.ac, self.clamp_limit, float(fb),
                             float(hold), float(window), float(longest)])
        self.band2 = np.ascontiguousarray(band2 if fb else np.zeros((1, 2)), float).reshape(-1, 2)
        self.peak = np.ascontiguousarray(peak if fb else np.zeros((1, 2)), float).reshape(-1, 2)
        self.st = np.zeros(len(_STATE))
        self._rec = None
        self.reset()

    sx1, sx2, sy1, sy2, mx, my, px, py, cx, cy, hold, refx, refy, until = (
        _state_property(k) for k in range(len(_STATE)))

    def reset(self) -> None:
        self.st[:] = 0.0
        self.fired: Supervised | None = None

    def tick(self, n: int, wx: float, wy: float, bx: float, by: float, cx: bool, cy: bool) -> None:
        """Check tick ``n``: the readings, the feedback command applied, whether each axis was clamped.
        Raises :class:`Supervised` when a rule fires."""
        rule = check(self.par, self.st, self.band2, self.peak, n, wx, wy, bx, by, cx, cy)
        if rule:
            self.fire(rule, n, wx, wy, bx, by)

    def late(self, n: int) -> None:
        """Tick ``n`` came later than a period: :func:`late`."""
        late(self.par, self.st, n)

    def fire(self, rule: int, n: int, wx: float, wy: float, bx: float, by: float) -> None:
        """Raise the :class:`Supervised` of ``rule`` (what :func:`check` returned) at tick ``n``."""
        if rule == OVER_RANGE:
            self._over_range(n, wx, wy)
        ax = (rule - OSCILLATION) % 2
        if rule < PEAK:
            self._oscillation(n, ax)
        if rule < CLAMPING:
            self._peak_out(n, ax, (bx, by)[ax])
        self._clamping(n, ax)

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
