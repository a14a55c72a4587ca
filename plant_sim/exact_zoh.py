"""Exact propagation of the modal plant over an arbitrary interval with a held command.

The modal model of :mod:`plant_sim.modal` (eq. 10–11) is block-diagonal: mode ``k`` is the
2-state system ``x'' + 2 zeta w x' + w^2 x = f``, ``f = b_k^T m`` with ``m`` the input the modes
see. Over an interval ``dt`` with ``f`` held, its exact solution is

    [x; v](t0 + dt) = Phi(dt) [x; v](t0) + Gam(dt) f,

with ``sigma = zeta w``, ``wd = w sqrt(1 - zeta^2)``, ``E = exp(-sigma dt)``, ``c = cos(wd dt)``,
``s = sin(wd dt)`` (the matrix exponential of the mode's 2×2 block, in closed form):

    Phi = E [[c + sigma s / wd,  s / wd],
             [-w^2 s / wd,       c - sigma s / wd]],
    Gam = [(1 - Phi_00) / w^2,  E s / wd].

``Gam_0 = (1 - Phi_00) / w^2`` cancels for a short hold (``w dt`` ≪ 1, a command held for a fraction
of a period: ``1 - Phi_00 ≈ (w dt)^2 / 2``), so below ``w dt = 0.5`` it is summed as the Taylor series of
the step response, ``x^(k+2) = -2 sigma x^(k+1) - w^2 x^(k)`` from ``x = x' = 0``, ``x'' = 1`` (each term
below a half of the one before); above, the closed form ``-expm1(-sigma dt) + E (2 sin^2(wd dt / 2) -
sigma s / wd)`` loses at most ``2 zeta / (w dt)`` < 4 of relative precision.

The rest of the plant state (:class:`plant_sim.chain.ModalPlant`, the same layout
``s = [x_1..x_n, v_1..v_n, (m_held), (c_x1..c_xJ, c_y1..c_yJ)]``):

- the residual static compliance ``D`` (``w = C x + D m_held``): ``m_held`` becomes the held input;
- creep (:class:`plant_sim.hysteresis.Creep`), ``m = u + F c``, ``tau_j c_j' = u − c_j``: the relaxations
  move exactly, ``c ← a c + (1 − a) u`` with ``a = exp(−dt / tau_j)``, and the modes see ``F c`` as it was
  at the start of the interval (as the fixed-period update does, an error of order ``f dt / tau``).

Hysteresis is rate-independent: it acts on the command once, when it arrives, before this.

At ``dt = Ts`` this is the fixed-period ZOH of :mod:`plant_sim.zoh` (scipy's ``expm`` there, the
closed form here: equal to about 1e-15 relative). The functions are compiled (numba, ``nopython``,
IEEE order: no fastmath) and cached on disk; they are called from compiled loops and from Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_sim.jit import njit
from plant_sim.modal import ModalModel

__all__ = ["mode_coefficients", "advance", "output", "ExactModal"]


@njit
def _hold_x(w: float, sig: float, th: float, E: float, sw: float, dt: float) -> float:
    """``Gam_0``: the displacement after a unit modal force held for ``dt`` from rest (module docstring)."""
    if w * dt >= 0.5:
        h = math.sin(0.5 * th)
        return (-math.expm1(-sig * dt) + E * (2.0 * h * h - sig * sw)) / (w * w)
    p = 0.5 * dt * dt  # dt^k / k!, k = 2
    d1, d2 = 0.0, 1.0  # x^(k-1), x^(k)
    acc = p
    for k in range(3, 60):
        d1, d2 = d2, -2.0 * sig * d2 - w * w * d1
        p *= dt / k
        t = d2 * p
        acc += t
        if abs(t) < 1e-18 * abs(acc):
            break
    return acc


@njit
def mode_coefficients(omega: np.ndarray, zeta: np.ndarray, dt: float, phi: np.ndarray,
                      gam: np.ndarray) -> None:
    """``Phi(dt)`` into ``phi`` (n, 2, 2) and ``Gam(dt)`` into ``gam`` (n, 2) for every mode
    (module docstring); ``dt`` ≥ 0 (s)."""
    for k in range(omega.size):
        w, z = omega[k], zeta[k]
        sig = z * w
        wd = w * math.sqrt(1.0 - z * z)
        E = math.exp(-sig * dt)
        th = wd * dt
        c, s = math.cos(th), math.sin(th)
        sw = s / wd
        phi[k, 0, 0] = E * (c + sig * sw)
        phi[k, 0, 1] = E * sw
        phi[k, 1, 0] = -E * w * w * sw
        phi[k, 1, 1] = E * (c - sig * sw)
        gam[k, 0] = _hold_x(w, sig, th, E, sw, dt)
        gam[k, 1] = E * sw


@njit
def advance(s: np.ndarray, dt: float, ux: float, uy: float, omega: np.ndarray, zeta: np.ndarray,
            b: np.ndarray, n_held: int, tau: np.ndarray, frac: np.ndarray) -> None:
    """Advance the plant state ``s`` (layout of the module docstring) in place by ``dt`` (s) with the
    tube input ``(ux, uy)`` (V, after DAC, amplifier and hysteresis) held over it.

    Parameters
    ----------
    omega, zeta, b : the model's modes (n,), (n,) and input gains (n, 2).
    n_held : 2 when the state carries the held input for ``D`` (a model with ``d_static``), else 0.
    tau, frac : creep time constants (J,) and fractions (2, J); ``J = 0``: no creep.
    """
    n = omega.size
    J = tau.size
    o = 2 * n + n_held
    mx, my = ux, uy
    for j in range(J):  # the modes see the creep as it is at the start of the interval
        mx += frac[0, j] * s[o + j]
        my += frac[1, j] * s[o + J + j]
    for k in range(n):
        w, z = omega[k], zeta[k]
        sig = z * w
        wd = w * math.sqrt(1.0 - z * z)
        E = math.exp(-sig * dt)
        th = wd * dt
        c, sn = math.cos(th), math.sin(th)
        sw = sn / wd
        g0 = _hold_x(w, sig, th, E, sw, dt)
        f = b[k, 0] * mx + b[k, 1] * my
        x, v = s[k], s[n + k]
        s[k] = E * (c + sig * sw) * x + E * sw * v + g0 * f
        s[n + k] = -E * w * w * sw * x + E * (c - sig * sw) * v + E * sw * f
    if n_held:
        s[2 * n], s[2 * n + 1] = mx, my
    for j in range(J):
        g = -math.expm1(-dt / tau[j])  # 1 - a_j
        s[o + j] += g * (ux - s[o + j])
        s[o + J + j] += g * (uy - s[o + J + j])


@njit
def output(s: np.ndarray, c: np.ndarray, d: np.ndarray, n_held: int) -> tuple[float, float]:
    """``w = C x + D m_held`` (m) of the state ``s``; ``c`` (2, n), ``d`` (2, 2)."""
    n = c.shape[1]
    wx = wy = 0.0
    for k in range(n):
        wx += c[0, k] * s[k]
        wy += c[1, k] * s[k]
    if n_held:
        mx, my = s[2 * n], s[2 * n + 1]
        wx += d[0, 0] * mx + d[0, 1] * my
        wy += d[1, 0] * mx + d[1, 1] * my
    return wx, wy


@dataclass
class ExactModal:
    """A model's arrays as :func:`advance` and :func:`output` take them, on the state layout of
    :class:`plant_sim.chain.ModalPlant` (so ``ModalPlant.s`` can be advanced by any interval)."""

    omega: np.ndarray
    zeta: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    n_held: int
    tau: np.ndarray
    frac: np.ndarray

    @classmethod
    def from_model(cls, model: ModalModel) -> ExactModal:
        cr = model.creep
        held = 2 if np.any(model.d_static != 0) else 0
        tau = np.empty(0) if cr is None else np.ascontiguousarray(cr.tau_s, float)
        frac = np.empty((2, 0)) if cr is None else np.ascontiguousarray(cr.fraction, float)
        f = lambda a: np.ascontiguousarray(a, float)  # noqa: E731
        return cls(f(model.omega_rad_s), f(model.zeta), f(model.b), f(model.c), f(model.d_static), held,
                   tau, frac)

    @property
    def n_states(self) -> int:
        return 2 * self.omega.size + self.n_held + 2 * self.tau.size

    def advance(self, s: np.ndarray, dt: float, ux: float, uy: float) -> None:
        """:func:`advance` ``s`` in place by ``dt`` with ``(ux, uy)`` held."""
        advance(s, float(dt), float(ux), float(uy), self.omega, self.zeta, self.b, self.n_held, self.tau,
                self.frac)

    def output(self, s: np.ndarray) -> tuple[float, float]:
        return output(s, self.c, self.d, self.n_held)
