"""Beam-theory references for the tube (validation of the FE model, DESIGN.md §2)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

from plant_sim.fe.material import axial_modulus, d31
from plant_sim.fe.tube_config import TubeConfig

__all__ = ["section", "tip_mass_root", "euler_bernoulli_f1", "chen_deflection"]


def section(cfg: TubeConfig) -> tuple[float, float]:
    """Area and second moment of area of the concentric tube section."""
    ro, ri = cfg.tube.r_out, cfg.tube.r_in
    return np.pi * (ro**2 - ri**2), 0.25 * np.pi * (ro**4 - ri**4)


def tip_mass_root(mu: float, j: float, lo: float = 0.05, hi: float = 2.5) -> float:
    """Smallest root lambda of the clamped-free characteristic equation with a tip mass.

    ``1 + cos l cosh l + mu l (cos l sinh l - sin l cosh l)
    - j l^3 (sin l cosh l + cos l sinh l) + mu j l^4 (1 - cos l cosh l) = 0``,
    ``mu = M / (rho A L)``, ``j = J / (rho A L^3)``.
    """
    def f(lam: float) -> float:
        c, s, ch, sh = np.cos(lam), np.sin(lam), np.cosh(lam), np.sinh(lam)
        return (1 + c * ch + mu * lam * (c * sh - s * ch) - j * lam**3 * (s * ch + c * sh)
                + mu * j * lam**4 * (1 - c * ch))
    grid = np.linspace(lo, hi, 500)
    vals = [f(x) for x in grid]
    for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:], strict=True):
        if fa == 0.0:
            return float(a)
        if fa * fb < 0:
            return float(brentq(f, a, b, xtol=1e-14))
    raise ValueError("no root in range")


def euler_bernoulli_f1(cfg: TubeConfig, tip_mass: float = 0.0, tip_inertia: float = 0.0) -> float:
    """First bending frequency (Hz) of the clamped-free tube, optionally with a tip mass."""
    A, I = section(cfg)
    rho = cfg.material_data["density"]
    E = axial_modulus(cfg.material_data)
    L = cfg.tube.length
    m_beam = rho * A * L
    lam = tip_mass_root(tip_mass / m_beam, tip_inertia / (m_beam * L**2))
    return float(lam**2 * np.sqrt(E * I / (rho * A * L**4)) / (2 * np.pi))


def chen_deflection(cfg: TubeConfig, volts: float = 1.0) -> float:
    """Chen (1992) static tip deflection for ±V on opposite quadrants (twin-electrode mode).

    ``dx = 2 sqrt(2) |d31| V L^2 / (pi D h)``, D the mean diameter, h the wall.
    """
    t = cfg.tube
    D = t.outer_diameter - t.wall
    return float(2 * np.sqrt(2) * abs(d31(cfg.material_data)) * volts * t.length**2 / (np.pi * D * t.wall))
