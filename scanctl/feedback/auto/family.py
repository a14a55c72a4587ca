"""The design model's family and its axes as the loop sees them (closed form, no ``expm``).

The family ``P_(d,g)`` is the design model with every mode frequency ``× (1 + d)`` and the static
gain ``× (1 + g)``; each member's axis ``l`` is the paper's SISO subsystem, eq. (11),
``x_k'' + 2 zeta_k w_k x_k' + w_k^2 x_k = b_k u_l``, ``w_l = sum_k c_k x_k`` (the modal form of
eq. (10) with the model's damping), plus the residual compliance, sampled under ZOH.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from plant_sim.modal import ModalModel

__all__ = ["scaled_model", "AxisModel", "axis_models"]


def scaled_model(m: ModalModel, d: float, g: float = 0.0) -> ModalModel:
    """The design model with every frequency ``× (1 + d)`` and the static gain ``× (1 + g)``
    (every modal input gain ``× (1 + d)^2 (1 + g)``: a mass change leaves the stiffness alone).

    Parameters
    ----------
    m : the design model.
    d : relative change of every mode frequency ``omega_k`` of eq. (10).
    g : relative change of the static gain ``sum_k c_k b_k / omega_k^2`` (and of the residual).
    """
    return dataclasses.replace(m, omega_rad_s=m.omega_rad_s * (1 + d), b=m.b * (1 + d) ** 2 * (1 + g),
                               d_static=m.d_static * (1 + g))


@dataclass(frozen=True)
class AxisModel:
    """One axis of a modal model under ZOH: the modes that axis drives and sees (exact, closed form).

    Each mode of eq. (11) sampled exactly: ``Ad = expm(A Ts)``, ``Bd = int_0^Ts expm(A t) dt B``
    for ``A = [[0, 1], [-w^2, -2 zeta w]]``, ``B = [0, 1]``, written out per mode.
    """

    Ad: np.ndarray  # (m, 2, 2)
    Bd: np.ndarray  # (m, 2)
    r: np.ndarray  # (m,) c_k b_k of the axis
    d: float  # residual compliance, answers to the held input
    Ts: float

    @classmethod
    def of(cls, model: ModalModel, Ts: float, ax: int) -> AxisModel:
        """Axis ``ax`` (0: x, 1: y) of ``model`` at the period ``Ts``."""
        r_all = model.c[ax] * model.b[:, ax]
        keep = np.abs(r_all) > 1e-9 * np.abs(r_all).max()
        w, z = model.omega_rad_s[keep], model.zeta[keep]
        wd = w * np.sqrt(1 - z**2)
        e, c, sn = np.exp(-z * w * Ts), np.cos(wd * Ts), np.sin(wd * Ts) / wd
        Ad = np.empty((w.size, 2, 2))
        Ad[:, 0, 0], Ad[:, 0, 1] = e * (c + z * w * sn), e * sn
        Ad[:, 1, 0], Ad[:, 1, 1] = -e * w * w * sn, e * (c - z * w * sn)
        Bd = np.stack([(1 - Ad[:, 1, 1] - 2 * z * w * Ad[:, 0, 1]) / w**2, Ad[:, 0, 1]], axis=1)
        return cls(Ad, Bd, r_all[keep], float(model.d_static[ax, ax]), Ts)

    def loop_frf(self, f: np.ndarray | None, zi: np.ndarray | None = None) -> np.ndarray:
        """``G(z) z^-1`` (the computational delay included) at ``f`` (what :func:`..tuning.axis_response`
        gives, over z); ``zi = exp(-j 2 pi f Ts)`` when the caller has it."""
        if zi is None:
            zi = np.exp(-2j * np.pi * np.asarray(f, float) * self.Ts)
        zi2 = zi * zi
        out = np.full(zi.shape, self.d, complex)
        out *= zi
        for (a00, a01), (a10, a11), (b0, b1), r in zip(self.Ad[:, 0], self.Ad[:, 1], self.Bd, self.r,
                                                      strict=True):
            # x(z)/F(z) = (b0 z^-1 + (a01 b1 - a11 b0) z^-2) / (1 - tr z^-1 + det z^-2)
            num = b0 * zi + (a01 * b1 - a11 * b0) * zi2
            den = 1.0 - (a00 + a11) * zi + (a00 * a11 - a01 * a10) * zi2
            num /= den
            num *= r
            out += num
        out *= zi
        return out

    def rho(self, Ak: np.ndarray, Bk: np.ndarray, Ck: np.ndarray, Dk: float) -> float:
        """Spectral radius of this axis's discrete loop (plant, held input, controller, delay).

        Parameters
        ----------
        Ak, Bk, Ck, Dk : the controller's state space (error in, command out).
        """
        m = self.r.size
        n = 2 * m + 1
        nc = Ak.shape[0]
        N = n + nc + 1
        A = np.zeros((N, N))
        Cp = np.zeros(n)
        for k in range(m):
            A[2 * k: 2 * k + 2, 2 * k: 2 * k + 2] = self.Ad[k]
            A[2 * k: 2 * k + 2, N - 1] = self.Bd[k]  # modal force b_k u: r_k = c_k b_k goes to C
            Cp[2 * k] = self.r[k]
        A[n - 1, N - 1] = 1.0  # the held input, seen through d
        Cp[n - 1] = self.d
        A[n: n + nc, :n] = -np.outer(Bk, Cp)
        A[n: n + nc, n: n + nc] = Ak
        A[N - 1, :n] = -Dk * Cp
        A[N - 1, n: n + nc] = Ck
        return float(np.max(np.abs(np.linalg.eigvals(A))))


def axis_models(models: list[ModalModel], Ts: float) -> list[AxisModel]:
    """Each model's axes (y only where it differs from x: the loop runs one controller on both)."""
    out = []
    for m in models:
        sx, sy = AxisModel.of(m, Ts, 0), AxisModel.of(m, Ts, 1)
        same = (sx.r.shape == sy.r.shape and np.allclose(sx.r, sy.r, rtol=1e-6) and np.allclose(
            sx.Ad, sy.Ad, rtol=1e-9, atol=1e-12) and np.isclose(sx.d, sy.d, rtol=1e-6))
        out += [sx] if same else [sx, sy]
    return out
