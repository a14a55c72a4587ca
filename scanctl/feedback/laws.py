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

The scanner file's ``controller`` section that sets all of these is declared in
:mod:`scanctl.config.controller`.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from plant_sim.jit import csr, csr_matvec, njit
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings, Notch, Term

__all__ = ["filter_discrete", "notch_discrete", "term_discrete", "controller_ss", "law_update",
           "AxisController"]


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
