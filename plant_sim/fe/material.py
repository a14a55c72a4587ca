"""Piezoelectric material tensors: Voigt data to full tensors, and radial poling frames.

Constitutive law in stress-charge form (paper §2): ``T = c^E S - e E``, ``D = e S + eps^S E``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EPS0", "VOIGT", "VOIGT_PAIRS", "voigt_matrices", "to_tensors", "d31", "axial_modulus",
           "radial_frames", "rotated_voigt"]


EPS0 = 8.8541878128e-12  # F/m

# Voigt index of the symmetric pair (i, j), order (11, 22, 33, 23, 13, 12).
VOIGT = np.array([[0, 5, 4], [5, 1, 3], [4, 3, 2]])
VOIGT_PAIRS = [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]


def voigt_matrices(m: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local (poling = axis 3) Voigt matrices ``c^E`` (6x6), ``e`` (3x6), ``eps^S`` (3x3)."""
    c = np.zeros((6, 6))
    c[0, 0] = c[1, 1] = m["c11"]
    c[2, 2] = m["c33"]
    c[0, 1] = c[1, 0] = m["c12"]
    c[0, 2] = c[2, 0] = c[1, 2] = c[2, 1] = m["c13"]
    c[3, 3] = c[4, 4] = m["c44"]
    c[5, 5] = m["c66"]
    e = np.zeros((3, 6))
    e[2, 0] = e[2, 1] = m["e31"]
    e[2, 2] = m["e33"]
    e[0, 4] = e[1, 3] = m["e15"]
    eps = np.diag([m["eps11_rel"], m["eps11_rel"], m["eps33_rel"]]) * EPS0
    return c, e, eps


def to_tensors(c: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voigt ``c`` (6x6) and ``e`` (3x6) to full tensors ``c_ijkl`` and ``e_ikl``."""
    v = VOIGT
    return c[v[:, :, None, None], v[None, None, :, :]], e[:, v]


def d31(m: dict[str, float]) -> float:
    """Strain-charge coefficient d31 = (e s^E)_31 in m/V, from the stress-charge data."""
    c, e, _ = voigt_matrices(m)
    return float((e @ np.linalg.inv(c))[2, 0])


def axial_modulus(m: dict[str, float]) -> float:
    """Young's modulus along local axis 2 (the tube axis), short circuit: 1 / s^E_22."""
    c, _, _ = voigt_matrices(m)
    return float(1.0 / np.linalg.inv(c)[1, 1])


def radial_frames(theta: np.ndarray, poling_sign: float) -> np.ndarray:
    """Rotation ``Q[..., a, i]``: local axis a (1 = hoop, 2 = axial, 3 = poling) in global i.

    Local 3 is ``poling_sign * e_r``; the frame (e_theta, e_z, ±e_r) is completed so that it
    stays right-handed (outward poling: e_theta x e_z = e_r).
    """
    ct, st = np.cos(theta), np.sin(theta)
    z = np.zeros_like(theta)
    one = np.ones_like(theta)
    e_theta = np.stack([-st, ct, z], -1)
    e_z = np.stack([z, z, one], -1)
    e_r = np.stack([ct, st, z], -1)
    a1 = e_theta * poling_sign  # keep the frame right-handed when poling points inward
    return np.stack([a1, e_z, poling_sign * e_r], -2)


def rotated_voigt(
    m: dict[str, float], theta: np.ndarray, poling_sign: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global Voigt ``C`` (..., 6, 6), ``E`` (..., 3, 6), ``EPS`` (..., 3, 3) at angles ``theta``.

    The 4th-, 3rd- and 2nd-order tensors are rotated with the local frame at each angle:
    ``C_ijkl = Q_ai Q_bj Q_ck Q_dl c_abcd`` and so on.
    """
    c, e, eps = voigt_matrices(m)
    c4, e3 = to_tensors(c, e)
    q = radial_frames(np.asarray(theta, float), poling_sign)
    C4 = np.einsum("...ai,...bj,...ck,...dl,abcd->...ijkl", q, q, q, q, c4, optimize=True)
    E3 = np.einsum("...ai,...bk,...cl,abc->...ikl", q, q, q, e3, optimize=True)
    EPS = np.einsum("...ai,...bj,ab->...ij", q, q, eps, optimize=True)
    I = [p[0] for p in VOIGT_PAIRS]
    J = [p[1] for p in VOIGT_PAIRS]
    Cv = C4[..., I, J, :, :][..., :, I, J]
    Ev = E3[..., :, I, J]
    return Cv, Ev, EPS
