"""Feedback controllers of the 2DOF scheme (paper Fig. 3), discrete, per axis.

The outer loop is the paper's SISO PI on the tracking error ``e = w_ref - w``. Because a PI
alone on a 0.5 %-damped 850 Hz mode is stable only for tiny gains (≈ 10 Hz bandwidth), an inner
**positive position feedback** (PPF) loop damps the first bending mode first:

``C_ppf(s) = Gamma * omega_f^2 / (s^2 + 2 zeta_f omega_f s + omega_f^2)``, fed back positively
on the displacement (Fanson & Caughey, AIAA J. 28:717, 1990; on a piezo tube scanner with its
displacement sensor: Mahmood & Moheimani, Rev. Sci. Instrum. 80:063705, 2009). It acts on the
tracking error rather than on ``w`` itself, so a perfectly tracked feedforward leaves it
silent: ``u_fb = PI(e) - C_ppf(e)``. The default damping loop is **band-limited velocity
feedback** on the error, ``C_v(s) = g wc^2 s / (s^2 + 2 zeta_c wc s + wc^2)`` (direct velocity
feedback, Balas, J. Guid. Control 2:252, 1979; on nanopositioners: Fleming & Leang, *Design,
Modeling and Control of Nanopositioning Systems*, Springer 2014, ch. 8), which has no static
gain and so never amplifies the slow part of a raster error as PPF's positive static gain does.

With 1.5 samples of loop delay, the velocity loop turns destabilising at the tube's higher
bending modes (14.3 and 25 kHz on the paper's tube: the delay's phase there exceeds 90°), so
the damping path may pass a **band-stop** (notch) filter
``N(s) = (s^2 + 2 zeta_z wn s + wn^2) / (s^2 + 2 zeta_p wn s + wn^2)`` before it is added: a wide
one (zeta_p ~ 1) lowers the loop gain at those modes and lets the first mode be damped
several times harder (notch filters on piezo scanners: Abramovitch, Andersson, Pao & Schitter,
"A tutorial on the mechanisms, dynamics, and control of atomic force microscopes", ACC 2007,
§V). It is discretised by the bilinear map prewarped at wn, so the stop band sits where designed.

The controller output computed from the sample at tick n is applied at tick n + 1 (one-sample
computational delay). :func:`controller_ss` is the same controller as a discrete state-space
system, which the loop check and the gain design use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm

from plant_sim.schema import ConfigError, flag, one_of, parse_section, real, section, setting

__all__ = ["PPF", "Velocity", "Notch", "ControllerSettings", "parse_controller", "filter_discrete",
           "notch_discrete", "controller_ss", "AxisController"]


_GAIN = real(lo=0.0)
_FREQ = real(lo=0.0, lo_open=True)
_ZETA = real(0.0, 2.0, lo_open=True)


@dataclass(frozen=True)
class PPF:
    """``controller.ppf``: positive position feedback on the error."""

    gain: float = setting(0.0, _GAIN, "Gamma, V/m; the loop gain Gamma * G0 must stay below 1")
    freq_hz: float = setting(850.0, _FREQ, "filter frequency, Hz")
    zeta: float = setting(0.3, _ZETA, "filter damping")


@dataclass(frozen=True)
class Velocity:
    """``controller.velocity``: band-limited velocity feedback on the error."""

    gain: float = setting(0.0, _GAIN, "V s/m on the filtered error rate")
    cutoff_hz: float = setting(3000.0, _FREQ, "2nd-order roll-off of the differentiator, Hz")
    zeta: float = setting(0.7071, _ZETA, "damping of the roll-off (1/sqrt(2): Butterworth)")


@dataclass(frozen=True)
class Notch:
    """``controller.notch``: a band-stop on the damping path."""

    freq_hz: float = setting(0.0, real(lo=0.0), "centre of the stop band, Hz; 0: no notch")
    zeta_zero: float = setting(0.0, real(0.0, 2.0), "depth: 0 is a full null at freq_hz")
    zeta_pole: float = setting(0.7, real(0.0, 4.0, lo_open=True), "width: larger is wider")

    def check(self, field: str) -> None:
        if self.freq_hz > 0 and self.zeta_pole <= self.zeta_zero:
            raise ConfigError(f"{field}.zeta_pole",
                              f"must exceed zeta_zero ({self.zeta_zero:g}) for a stop band, "
                              f"got {self.zeta_pole:g}")


@dataclass(frozen=True)
class ControllerSettings:
    """The scanner config's ``controller`` section: PI + damping loop (+ notch) per axis."""

    kp: float = setting(0.0, _GAIN, "proportional gain, V/m")
    ki: float = setting(0.0, _GAIN, "integral gain, V/(m s)")
    damping: str = setting("ppf", one_of("ppf", "velocity", "none"), "the damping loop")
    ppf: PPF = setting(PPF(), section(PPF), "positive position feedback block")
    velocity: Velocity = setting(Velocity(), section(Velocity), "velocity feedback block")
    notch: Notch = setting(Notch(), section(Notch), "band-stop on the damping path")
    antiwindup: bool = setting(True, flag, "stop integrating into a saturation")

    def damping_filter(self) -> tuple[float, float, float, float]:
        """``(freq_hz, zeta, c_q, c_qd)``: the damping loop's 2nd-order filter on ``e``,
        ``q'' + 2 zeta w q' + w^2 q = e``, and its output ``c_q q + c_qd q'`` added to u_fb."""
        if self.damping == "ppf" and self.ppf.gain > 0:
            w = 2 * np.pi * self.ppf.freq_hz
            return self.ppf.freq_hz, self.ppf.zeta, -self.ppf.gain * w * w, 0.0
        if self.damping == "velocity" and self.velocity.gain > 0:
            w = 2 * np.pi * self.velocity.cutoff_hz
            return self.velocity.cutoff_hz, self.velocity.zeta, 0.0, self.velocity.gain * w * w
        return 1000.0, 1.0, 0.0, 0.0


def parse_controller(raw: Any, field: str = "controller") -> ControllerSettings:
    """Controller settings from a scanner config's ``controller`` section (``None``: defaults)."""
    return parse_section(ControllerSettings, raw, field)


def filter_discrete(freq_hz: float, zeta: float, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation of ``q'' + 2 zeta w q' + w^2 q = e``: ``(q, q')+ = Af (q, q') + bf e``."""
    w = 2 * np.pi * freq_hz
    F = np.zeros((3, 3))
    F[0, 1] = 1.0
    F[1, 0], F[1, 1], F[1, 2] = -w * w, -2 * zeta * w, 1.0
    E = expm(F * Ts)
    return E[:2, :2], E[:2, 2]


def notch_discrete(n: Notch, Ts: float) -> tuple[float, float, float, float, float]:
    """``(b0, b1, b2, a1, a2)`` of the notch under the bilinear map prewarped at its centre;
    ``(1, 0, 0, 0, 0)`` (a wire) when ``freq_hz`` is 0. The centre must lie below Nyquist."""
    if n.freq_hz <= 0:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    if n.freq_hz >= 0.5 / Ts:
        raise ConfigError("controller.notch.freq_hz",
                          f"{n.freq_hz:g} Hz is not below the Nyquist frequency {0.5 / Ts:g} Hz")
    wn = 2 * np.pi * n.freq_hz
    k = wn / np.tan(wn * Ts / 2)  # s = k (z - 1) / (z + 1), exact at wn
    # s^2 + 2 zeta wn s + wn^2 times (z + 1)^2, in powers of z^-1
    nb, da = ([k * k + 2 * zt * wn * k + wn * wn, 2 * (wn * wn - k * k), k * k - 2 * zt * wn * k + wn * wn]
              for zt in (n.zeta_zero, n.zeta_pole))
    return nb[0] / da[0], nb[1] / da[0], nb[2] / da[0], da[1] / da[0], da[2] / da[0]


def controller_ss(s: ControllerSettings, Ts: float) -> tuple[np.ndarray, ...]:
    """``(A, B, C, D)``: :class:`AxisController` as ``x+ = A x + B e``, ``y = C x + D e`` with
    ``x = [integ, q, q', n1, n2]`` (n1, n2 the notch's transposed-direct-form states); ``y`` is
    the output computed at a tick, applied at the next (the delay is not included)."""
    f, z, c_q, c_qd = s.damping_filter()
    Af, bf = filter_discrete(f, z, Ts)
    b0, b1, b2, a1, a2 = notch_discrete(s.notch, Ts)
    ki_ts = s.ki * Ts
    A = np.zeros((5, 5))
    A[0, 0] = 1.0
    A[1:3, 1:3] = Af
    # v = c_q q + c_qd q' enters the notch: y_n = b0 v + n1; n1+ = b1 v - a1 y_n + n2; n2+ = b2 v - a2 y_n
    A[3, 1:3] = (b1 - a1 * b0) * np.array([c_q, c_qd])
    A[3, 3], A[3, 4] = -a1, 1.0
    A[4, 1:3] = (b2 - a2 * b0) * np.array([c_q, c_qd])
    A[4, 3] = -a2
    B = np.array([ki_ts, bf[0], bf[1], 0.0, 0.0])
    C = np.array([1.0, b0 * c_q, b0 * c_qd, 1.0, 0.0])
    return A, B, C, s.kp + ki_ts


class AxisController:
    """PI + damping filter (+ notch) on one axis, with anti-windup and the one-sample delay.
    Scalar, allocation-free.

    ``update(e, saturated)`` returns the feedback voltage to apply *now* (computed last tick)
    and computes the next one from ``e``.
    """

    def __init__(self, s: ControllerSettings, Ts: float):
        self.kp, self.ki_ts = s.kp, s.ki * Ts
        self.antiwindup = s.antiwindup
        f, z, self.c_q, self.c_qd = s.damping_filter()
        Af, bf = filter_discrete(f, z, Ts)
        self.a11, self.a12, self.a21, self.a22 = (float(v) for v in Af.ravel())
        self.b1, self.b2 = float(bf[0]), float(bf[1])
        self.n_b0, self.n_b1, self.n_b2, self.n_a1, self.n_a2 = notch_discrete(s.notch, Ts)
        self.reset()

    def reset(self) -> None:
        self.integ = 0.0
        self.q = 0.0
        self.qd = 0.0
        self.n1 = self.n2 = 0.0
        self.pending = 0.0

    def update(self, e: float, saturated_sign: float) -> float:
        out = self.pending
        # anti-windup: do not integrate further into the saturation the last output hit
        if not (self.antiwindup and saturated_sign * e > 0):
            self.integ += self.ki_ts * e
        q, qd = self.q, self.qd
        v = self.c_q * q + self.c_qd * qd
        y = self.n_b0 * v + self.n1
        self.n1 = self.n_b1 * v - self.n_a1 * y + self.n2
        self.n2 = self.n_b2 * v - self.n_a2 * y
        self.pending = self.kp * e + self.integ + y
        self.q = self.a11 * q + self.a12 * qd + self.b1 * e
        self.qd = self.a21 * q + self.a22 * qd + self.b2 * e
        return out
