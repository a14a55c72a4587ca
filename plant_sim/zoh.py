"""Exact zero-order-hold discretisation of the modal model (eq. 10) and its simulation.

Each mode ``x'' + 2 zeta w x' + w^2 x = b^T u`` is a 2-state system; under ZOH with period
``Ts`` its exact update is ``s[n+1] = Ad s[n] + Bd (b^T u[n])`` with
``[Ad Bd; 0 1] = expm([[A, B], [0, 0]] Ts)``.  The output ``w[n] = C x[n]`` is sampled at
``t_n = n Ts`` *before* ``u[n]`` acts, as an ADC read at the tick would see it; the residual
static compliance ``D`` of the model answers to the input held until then,
``w[n] = C x[n] + D u[n-1]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from plant_sim.modal import ModalModel

__all__ = ["DiscreteModal", "discretize", "simulate"]


@dataclass
class DiscreteModal:
    Ad: np.ndarray  # (n, 2, 2)
    Bd: np.ndarray  # (n, 2): response of (x, x') to a unit modal force held for Ts
    b: np.ndarray  # (n, 2)
    c: np.ndarray  # (2, n)
    Ts: float
    d: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # residual compliance (2, 2)

    @property
    def n_modes(self) -> int:
        return self.Ad.shape[0]

    def step(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One period: state ``s`` (n, 2) and held input ``u`` (2,) to the next state."""
        return np.einsum("nij,nj->ni", self.Ad, s) + self.Bd * (self.b @ u)[:, None]

    def output(self, s: np.ndarray, u_held: np.ndarray) -> np.ndarray:
        """``w = C x + D u`` of state ``s`` with ``u_held`` the input held until now."""
        return self.c @ s[:, 0] + self.d @ u_held


def discretize(model: ModalModel, Ts: float) -> DiscreteModal:
    n = model.n_modes
    Ad = np.empty((n, 2, 2))
    Bd = np.empty((n, 2))
    for k, (w, z) in enumerate(zip(model.omega_rad_s, model.zeta, strict=True)):
        F = np.zeros((3, 3))
        F[0, 1] = 1.0
        F[1, 0], F[1, 1], F[1, 2] = -w * w, -2 * z * w, 1.0
        E = expm(F * Ts)
        Ad[k], Bd[k] = E[:2, :2], E[:2, 2]
    return DiscreteModal(Ad, Bd, model.b.copy(), model.c.copy(), Ts, model.d_static.copy())


def simulate(model: ModalModel, u: np.ndarray, Ts: float) -> np.ndarray:
    """Outputs ``w`` (N, 2) at the ticks for held inputs ``u`` (N, 2), from rest.

    Each mode is run as its exact ZOH transfer function
    ``x(z) = [1 0] (zI - Ad)^-1 Bd * (b^T u)(z)`` with :func:`scipy.signal.lfilter`.
    """
    from scipy.signal import lfilter  # 0.6 s to import: only for offline simulation

    d = discretize(model, Ts)
    u = np.asarray(u, float)
    w = np.zeros((u.shape[0], 2))
    for k in range(d.n_modes):
        A, B = d.Ad[k], d.Bd[k]
        den = [1.0, -np.trace(A), np.linalg.det(A)]
        # numerator of [1 0] adj(zI - A) B: z*B0 + (A01*B1 - A11*B0)
        num = [0.0, B[0], A[0, 1] * B[1] - A[1, 1] * B[0]]
        x = lfilter(num, den, u @ d.b[k])
        w += np.outer(x, d.c[:, k])
    w[1:] += u[:-1] @ d.d.T
    return w
