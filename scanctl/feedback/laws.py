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

In parallel with all of these the controller may carry **second-order terms**
(``controller.terms``), each ``c / (s - p) + conj(c) / (s - conj(p))`` with the pole ``p`` at
``freq_hz`` and damping ``zeta`` and the complex residue ``c = gain * exp(j phase)``, discretised
impulse-invariantly (``Ts c z / (z - e^{p Ts})`` + conjugate), so the same term means the same
continuous controller at any rate. An undamped term (``zeta = 0``) is a resonator: infinite loop
gain at its frequency, the internal model of a periodic disturbance there (Francis & Wonham,
Automatica 12:457, 1976); a raster's errors are periodic at the harmonics of its fast axis. Damped
terms shape the loop between them (any controller with those poles is such a sum: a partial-fraction
or modal controller). ``gains: auto`` designs all of them per job (:mod:`.design`).

The controller output computed from the sample at tick n is applied at tick n + 1 (one-sample
computational delay). :func:`controller_ss` is the same controller as a discrete state-space
system, which the loop check and the gain design use, and which :class:`AxisController` runs as
one fused matrix product per tick (the integrator apart, for anti-windup).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm

from plant_sim.jit import csr, csr_matvec, njit
from plant_sim.schema import (
    ConfigError,
    flag,
    one_of,
    optional,
    parse_section,
    real,
    section,
    section_schema,
    setting,
    typed,
    whole,
)

__all__ = ["PPF", "Velocity", "Notch", "Term", "AutoSettings", "ControllerSettings", "FIXED_KEYS",
           "parse_controller", "filter_discrete", "notch_discrete", "term_discrete", "controller_ss",
           "law_update", "AxisController"]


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
class Term:
    """``controller.terms[i]``: a parallel second-order term (a mode of the controller)."""

    freq_hz: float = setting(parse=_FREQ, doc="pole frequency, Hz")
    gain: float = setting(parse=_GAIN, doc="|c|, the residue's modulus, V/(m s)")
    zeta: float = setting(0.0, real(0.0, 1.0, hi_open=True), "pole damping; 0: a resonator")
    phase_deg: float = setting(0.0, real(-180.0, 180.0), "the residue's phase, degrees")

    @property
    def residue(self) -> complex:
        """``c`` in V/(m s)."""
        return self.gain * np.exp(1j * np.deg2rad(self.phase_deg))


def _terms(value: Any, field: str) -> tuple[Term, ...]:
    if not isinstance(value, list | tuple):
        raise ConfigError(field, f"must be a list of terms, got {type(value).__name__}")
    return tuple(parse_section(Term, v, f"{field}[{i}]") for i, v in enumerate(value))


typed(_terms, {"type": "array", "items": section_schema(Term)})


@dataclass(frozen=True)
class AutoSettings:
    """``controller.auto``: what a ``gains: auto`` design must guarantee, and its structure."""

    ms_max: float = setting(2.5, real(1.2, 10.0), "|S| bound on every mode frequency ±uncertainty")
    uncertainty: float | None = setting(None, optional(real(0.0, 0.2, lo_open=True)),
                                        "relative mode-frequency error the |S| bound holds for; null: the "
                                        "design model's (an FE model: 0.12; scanctl/feedback/uncertainty.py)")
    gain_uncertainty: float | None = setting(None, optional(real(0.0, 0.2)),
                                             "relative static-gain error designed for; null: the design "
                                             "model's (an FE model: 0.15)")
    stability_range: float = setting(0.05, real(0.0, 0.5, lo_open=True),
                                     "stay stable for mode-frequency errors up to this")
    harmonics: int = setting(8, whole(0, 16), "resonators at the fast axis' harmonics, at most")
    k_max: float = setting(5.0, real(0.1, 1000.0), "|K| G0 above 1.5 f1, at most (noise gain)")

    def check(self, field: str) -> None:
        if self.uncertainty is not None and self.stability_range < self.uncertainty:
            raise ConfigError(f"{field}.stability_range",
                              f"must be at least uncertainty ({self.uncertainty:g}), "
                              f"got {self.stability_range:g}")


@dataclass(frozen=True)
class ControllerSettings:
    """The scanner config's ``controller`` section: PI + damping loop (+ notch, + terms) per axis,
    or ``gains: auto`` (designed for each job from the design model, :mod:`.design`)."""

    gains: str = setting("fixed", one_of("fixed", "auto"),
                         "fixed: the gains below; auto: designed for each job")
    auto: AutoSettings = setting(AutoSettings(), section(AutoSettings), "what an auto design guarantees")
    kp: float = setting(0.0, _GAIN, "proportional gain, V/m")
    ki: float = setting(0.0, _GAIN, "integral gain, V/(m s)")
    damping: str = setting("velocity", one_of("ppf", "velocity", "none"), "the damping loop")
    ppf: PPF = setting(PPF(), section(PPF), "positive position feedback block")
    velocity: Velocity = setting(Velocity(), section(Velocity), "velocity feedback block")
    notch: Notch = setting(Notch(), section(Notch), "band-stop on the damping path")
    terms: tuple[Term, ...] = setting((), _terms, "parallel second-order terms (resonators, shaping)")
    antiwindup: bool = setting(True, flag, "stop integrating into a saturation")

    @property
    def is_auto(self) -> bool:
        return self.gains == "auto"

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


# the keys of fixed gains: meaningless (and refused) with ``gains: auto``
FIXED_KEYS = ("kp", "ki", "damping", "ppf", "velocity", "notch", "terms")


def parse_controller(raw: Any, field: str = "controller") -> ControllerSettings:
    """Controller settings from a scanner config's ``controller`` section.

    Parameters
    ----------
    raw : the section: a mapping, ``None`` (defaults: fixed, all gains 0) or the string ``auto``
        (short for ``{gains: auto}``).
    field : its dotted name, for errors.
    """
    if raw == "auto":
        raw = {"gains": "auto"}
    s = parse_section(ControllerSettings, raw, field)
    given = set(raw or {})
    if s.is_auto:
        for key in FIXED_KEYS:
            if key in given:
                raise ConfigError(f"{field}.{key}", "a fixed gain, but gains: auto designs the controller "
                                  "for each job; drop it, or say gains: fixed")
    elif "auto" in given:
        raise ConfigError(f"{field}.auto", "only with gains: auto")
    return s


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


def term_discrete(t: Term, Ts: float, field: str = "controller.terms") -> tuple[np.ndarray, ...]:
    """``(A, B, C, D)`` of one term, impulse invariant: ``Ts c z / (z - p) + conj``, ``p = e^{s_p Ts}``,
    realised on ``(Re x, Im x)`` of ``x+ = p x + e`` (a rotation: well conditioned at any rate).
    The frequency must lie below Nyquist."""
    if t.freq_hz >= 0.5 / Ts:
        raise ConfigError(f"{field}.freq_hz",
                          f"{t.freq_hz:g} Hz is not below the Nyquist frequency {0.5 / Ts:g} Hz")
    w = 2 * np.pi * t.freq_hz
    p = np.exp(w * (-t.zeta + 1j * np.sqrt(1.0 - t.zeta**2)) * Ts)
    c = t.residue * Ts
    A = np.array([[p.real, -p.imag], [p.imag, p.real]])
    cp = c * p
    return A, np.array([1.0, 0.0]), np.array([2 * cp.real, -2 * cp.imag]), 2 * c.real


def controller_ss(s: ControllerSettings, Ts: float) -> tuple[np.ndarray, ...]:
    """``(A, B, C, D)``: :class:`AxisController` as ``x+ = A x + B e``, ``y = C x + D e`` with
    ``x = [integ, q, q', n1, n2, terms...]`` (n1, n2 the notch's transposed-direct-form states, two
    states per term of nonzero gain); ``y`` is the output computed at a tick, applied at the next
    (the delay is not included)."""
    if s.is_auto:
        raise ValueError("gains: auto has no gains until it is designed for a job "
                         "(scanctl.feedback.design.controller_for)")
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
    D = s.kp + ki_ts
    blocks = [term_discrete(t, Ts, f"controller.terms[{i}]") for i, t in enumerate(s.terms) if t.gain > 0]
    if blocks:
        n = 5 + 2 * len(blocks)
        A = np.pad(A, ((0, n - 5), (0, n - 5)))
        B, C = np.pad(B, (0, n - 5)), np.pad(C, (0, n - 5))
        for k, (a, b, c, d) in enumerate(blocks):
            i = 5 + 2 * k
            A[i:i + 2, i:i + 2], B[i:i + 2], C[i:i + 2] = a, b, c
            D += d
    return A, B, C, D


@njit
def law_update(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, x: np.ndarray, y: np.ndarray,
               cs: np.ndarray, ki_ts: float, antiwindup: bool, e: float, saturated_sign: float) -> float:
    """One tick of :class:`AxisController`, compiled: the one implementation of the control law.

    ``x`` holds the states but the integrator, then ``e``; ``y`` is scratch of the same size;
    ``cs = [integ, pending]``. Returns the output computed last tick (the one-sample delay) and
    leaves the next one in ``cs[1]``. With ``antiwindup``, the integrator holds while ``e`` would
    drive it further into the saturation (``saturated_sign``: the sign the last output was clamped
    at, 0 when it was not).
    """
    out = cs[1]
    if not (antiwindup and saturated_sign * e > 0):
        cs[0] += ki_ts * e
    n = x.size - 1
    x[n] = e
    csr_matvec(indptr, indices, data, x, y)
    for i in range(n):
        x[i] = y[i]
    cs[1] = y[n] + cs[0]
    return out


class AxisController:
    """The controller of one axis, with anti-windup and the one-sample delay; allocation-free.

    It runs :func:`controller_ss`: the integrator as a scalar (so anti-windup can hold it), every
    other state through one fused product ``[x+; y] = [[A, B], [C, D]] [x; e]`` over that matrix's
    nonzero entries (:func:`law_update`, compiled), whatever the number of terms. The compiled loop
    (:mod:`scanctl.runtime.kernel`) calls :func:`law_update` on these same arrays; :meth:`update`
    is that call from Python, for loops whose driver is Python.

    ``update(e, saturated)`` returns the feedback voltage to apply *now* (computed last tick)
    and computes the next one from ``e``.
    """

    def __init__(self, s: ControllerSettings, Ts: float):
        A, B, C, D = controller_ss(s, Ts)
        self.kp, self.ki_ts = s.kp, s.ki * Ts
        self.antiwindup = s.antiwindup
        r = slice(1, A.shape[0])  # all but the integrator (state 0, which feeds y with C[0] = 1)
        n = A.shape[0] - 1
        self.M = np.block([[A[r, r], B[r, None]], [C[None, r], np.array([[D - self.ki_ts]])]])
        self.csr = csr(self.M)
        self.n = n
        self.x, self._y = np.zeros(n + 1), np.zeros(n + 1)
        self.cs = np.zeros(2)  # [integ, pending]
        self.reset()

    def reset(self) -> None:
        self.x[:] = 0.0
        self._y[:] = 0.0
        self.cs[:] = 0.0

    @property
    def integ(self) -> float:
        return float(self.cs[0])

    @property
    def pending(self) -> float:
        return float(self.cs[1])

    def update(self, e: float, saturated_sign: float) -> float:
        return law_update(*self.csr, self.x, self._y, self.cs, self.ki_ts, self.antiwindup, e, saturated_sign)
