"""The controller's structure: PI plus parallel second-order terms, linear in its parameters.

``K(z) = kp + ki Ts z/(z - 1) + sum_m Ts [c_m z/(z - p_m) + conj(c_m) z/(z - conj(p_m))]``
(:mod:`scanctl.feedback.laws`), the poles ``p_m`` fixed before the design: resonators (undamped,
at the job's harmonics: the internal model of its periodic errors, Francis & Wonham,
Automatica 12:457, 1976) and damped shaping terms (:func:`shaping_poles`). ``K = Phi theta`` is
linear in ``theta = [kp, ki, (Re c, Im c) per term]``, which is what makes each step of the design
a linear programme (Karimi & Galdos, Automatica 46:1388, 2010).
"""

from __future__ import annotations

import numpy as np

from scanctl.config.controller import ControllerSettings, Term
from scanctl.feedback.auto.family import AxisModel

__all__ = ["shaping_poles", "Basis", "closed_loop_rho"]


def shaping_poles(f1: float, Ts: float) -> list[tuple[float, float]]:
    """``(freq_hz, zeta)`` of the damped terms: around the first mode and at fractions of the rate,
    those below 0.4 of the rate (closer than 15 % to another one dropped).

    Parameters
    ----------
    f1 : the design model's first x mode (Hz).
    Ts : the period.
    """
    cand = [(0.5 * f1, 0.7), (f1, 0.3), (1.6 * f1, 0.5), (2.5 * f1, 0.5), (4 * f1, 0.5),
            (0.1 / Ts, 0.6), (0.2 / Ts, 0.6)]
    out: list[tuple[float, float]] = []
    for f, z in sorted(cand):
        if f < 0.4 / Ts and all(abs(f / g - 1) > 0.15 for g, _ in out):
            out.append((f, z))
    return out


class Basis:
    """``K = Phi theta``: the controller's frequency response as a linear map of its parameters
    ``theta = [kp, ki, (Re c, Im c) per term]``, each scaled to a loop gain of order one.

    Parameters
    ----------
    Ts : the period.
    G0 : the static gain the parameters are scaled by (m/V).
    f1 : the first mode (Hz), the integrator's scale.
    terms : ``(freq_hz, zeta)`` of every term.
    """

    def __init__(self, Ts: float, G0: float, f1: float, terms: list[tuple[float, float]]):
        self.Ts, self.G0, self.f1 = Ts, G0, f1
        self.freq = np.array([t[0] for t in terms], float)
        self.zeta = np.array([t[1] for t in terms], float)
        w = 2 * np.pi * self.freq
        self.p = np.exp(w * (-self.zeta + 1j * np.sqrt(1 - self.zeta**2)) * Ts)
        self.scale = np.concatenate([[1 / G0, 2 * np.pi * f1 / G0], np.repeat(w / G0, 2)])

    @property
    def n(self) -> int:
        return 2 + 2 * self.freq.size

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        """``(F, n)``: each parameter's contribution to ``K(e^{j w Ts})`` (no frequency may be a pole)."""
        z = np.exp(2j * np.pi * np.asarray(f_hz, float) * self.Ts)[:, None]
        a = self.Ts * z / (z - self.p)
        b = self.Ts * z / (z - np.conj(self.p))
        cols = np.empty((z.shape[0], self.n), complex)
        cols[:, 0] = 1.0
        cols[:, 1] = self.Ts * z[:, 0] / (z[:, 0] - 1)
        cols[:, 2::2] = a + b
        cols[:, 3::2] = 1j * (a - b)
        return cols * self.scale

    def ss(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(A, B, C, D)`` of ``theta``'s controller, states ``[integ, terms...]`` (as
        :func:`scanctl.feedback.laws.controller_ss` without the damping loop)."""
        v = theta * self.scale
        Ts = self.Ts
        m = self.freq.size
        n = 1 + 2 * m
        A, B, C = np.zeros((n, n)), np.zeros(n), np.zeros(n)
        ki_ts = max(v[1], 0.0) * Ts
        A[0, 0], B[0], C[0] = 1.0, ki_ts, 1.0
        D = v[0] + ki_ts
        c = (v[2::2] + 1j * v[3::2]) * Ts
        for k in range(m):
            i = 1 + 2 * k
            p = self.p[k]
            A[i: i + 2, i: i + 2] = [[p.real, -p.imag], [p.imag, p.real]]
            B[i] = 1.0
            cp = c[k] * p
            C[i], C[i + 1] = 2 * cp.real, -2 * cp.imag
            D += 2 * c[k].real
        return A, B, C, D

    def settings(self, theta: np.ndarray, antiwindup: bool = True) -> ControllerSettings:
        """The :class:`ControllerSettings` of ``theta`` (PI + terms, no damping loop)."""
        v = theta * self.scale
        c = v[2::2] + 1j * v[3::2]
        terms = tuple(Term(freq_hz=float(f), gain=float(abs(ck)), zeta=float(z),
                           phase_deg=float(np.rad2deg(np.angle(ck))))
                      for f, z, ck in zip(self.freq, self.zeta, c, strict=True) if abs(ck) > 0)
        return ControllerSettings(kp=float(v[0]), ki=float(max(v[1], 0.0)), damping="none",
                                  terms=terms, antiwindup=antiwindup)


def closed_loop_rho(axes: list[AxisModel], basis: Basis, theta: np.ndarray) -> float:
    """The worst spectral radius over ``axes`` (unused terms and an unused integrator left out:
    they are poles of nothing)."""
    A, B, C, D = basis.ss(theta)
    v = theta * basis.scale
    keep = [0] if v[1] > 0 else []
    for k in range(basis.freq.size):
        if v[2 + 2 * k] != 0 or v[3 + 2 * k] != 0:
            keep += [1 + 2 * k, 2 + 2 * k]
    keep = np.array(keep, int)
    A, B, C = A[np.ix_(keep, keep)], B[keep], C[keep]
    return max(S.rho(A, B, C, D) for S in axes)
