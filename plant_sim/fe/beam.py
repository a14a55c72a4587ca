"""Beam-theory references for the tube (validation of the FE model).

* Euler–Bernoulli clamped-free tube, optionally with a tip mass (:func:`euler_bernoulli_f1`).
* Timoshenko clamped-free tube with a rigid tip body whose centre of mass sits above the tube
  top (:func:`timoshenko_f1`, :func:`holder_body`).
* Chen's static deflection in twin-electrode drive (:func:`chen_deflection`).
* The static x->y coupling of an eccentric tube from the exact section of the eccentric
  annulus (:func:`eccentric_section`, :func:`beam_static_gain`).

All in SI units. These are independent of the FE code: they share only the config and the
material data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

from plant_sim.fe.material import axial_modulus, d31, voigt_matrices
from plant_sim.fe.tube_config import QUADRANTS, Tube, TubeConfig

__all__ = ["section", "tip_mass_root", "euler_bernoulli_f1", "TipBody", "holder_body",
           "shear_coefficient_tube", "timoshenko_parameters", "timoshenko_frequency_function",
           "timoshenko_f1", "chen_deflection", "eccentric_section", "beam_static_gain"]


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
    """First bending frequency (Hz) of the clamped-free tube, optionally with a tip mass.

    ``tip_inertia`` is the rotary inertia (kg m^2) about the tube top (the point where the
    tip mass sits in this model).
    """
    A, I = section(cfg)
    rho = cfg.material_data["density"]
    E = axial_modulus(cfg.material_data)
    L = cfg.tube.length
    m_beam = rho * A * L
    lam = tip_mass_root(tip_mass / m_beam, tip_inertia / (m_beam * L**2))
    return float(lam**2 * np.sqrt(E * I / (rho * A * L**4)) / (2 * np.pi))


@dataclass(frozen=True)
class TipBody:
    """A rigid body on the tube top.

    Attributes
    ----------
    mass : float
        kg.
    inertia : float
        Rotary inertia about a lateral axis through its own centre of mass, kg m^2.
    offset : float
        Height of its centre of mass above the tube top, m.
    """

    mass: float = 0.0
    inertia: float = 0.0
    offset: float = 0.0


def holder_body(cfg: TubeConfig) -> TipBody:
    """Holder and sample as one rigid :class:`TipBody` (solid cylinders stacked on the top).

    Each cylinder (mass m, height h, radius R = holder diameter / 2, or the tube's outer
    radius) has ``J = m (3 R^2 + h^2) / 12`` about its own centre, at ``h/2`` above its base;
    the two combine about their common centre of mass by the parallel-axis theorem.
    """
    h = cfg.holder
    if h is None:
        return TipBody()
    radius = 0.5 * (h.diameter or cfg.tube.outer_diameter)
    parts = [(h.mass, h.height, 0.5 * h.height),
             (h.sample_mass, h.sample_height, h.height + 0.5 * h.sample_height)]
    m = sum(p[0] for p in parts)
    zc = sum(p[0] * p[2] for p in parts) / m
    J = sum(mi * (3 * radius**2 + hi**2) / 12 + mi * (zi - zc) ** 2 for mi, hi, zi in parts)
    return TipBody(m, J, zc)


def shear_coefficient_tube(nu: float, m: float) -> float:
    """Cowper's (1966) shear coefficient of a hollow circular section, ``m = r_in / r_out``.

    ``k = 6 (1 + nu) (1 + m^2)^2 / ((7 + 6 nu) (1 + m^2)^2 + (20 + 12 nu) m^2)``
    (G. R. Cowper, "The shear coefficient in Timoshenko's beam theory", J. Appl. Mech. 33:335).
    """
    m2 = m * m
    return 6 * (1 + nu) * (1 + m2) ** 2 / ((7 + 6 * nu) * (1 + m2) ** 2 + (20 + 12 * nu) * m2)


def timoshenko_parameters(cfg: TubeConfig) -> dict[str, float]:
    """Section and material constants of the Timoshenko tube (SI).

    ``E = 1 / s^E_22`` along the axis (short circuit); the bending shear of a thin tube runs
    along the wall (axial-hoop, the isotropic plane of the radially poled ceramic), so
    ``G = c^E_66`` and ``nu = -s^E_12 / s^E_11`` for Cowper's coefficient.
    """
    m = cfg.material_data
    c, _, _ = voigt_matrices(m)
    s = np.linalg.inv(c)
    A, I = section(cfg)
    nu = -s[0, 1] / s[0, 0]
    k = shear_coefficient_tube(nu, cfg.tube.r_in / cfg.tube.r_out)
    return {"E": axial_modulus(m), "G": m["c66"], "nu": nu, "k": k, "A": A, "I": I,
            "rho": m["density"], "L": cfg.tube.length}


def timoshenko_frequency_function(cfg: TubeConfig, body: TipBody | None = None, *,
                                  rotary_inertia: bool = True):
    """``D(omega)``: zero at the bending eigenfrequencies of the clamped-free Timoshenko tube.

    Deflection w(x) and section rotation psi(x) obey, at angular frequency omega
    (Timoshenko 1921; Han, Benaroya & Wei 1999, J. Sound Vib. 225:935, eq. for the
    Timoshenko beam)::

        kGA (w'' - psi') + rho A omega^2 w = 0
        EI psi'' + kGA (w' - psi) + rho I omega^2 psi = 0

    clamped at x = 0 (``w = psi = 0``); at x = L a rigid body (mass M, inertia J_c about its
    own centre of mass, which sits at height c above the top, moving with ``w + c psi`` and
    turning with ``psi``) gives the natural boundary conditions of
    ``U - omega^2 T`` with ``T = ... + M (w + c psi)^2 / 2 + J_c psi^2 / 2``::

        kGA (w' - psi) = omega^2 M (w + c psi)
        EI psi'        = omega^2 (M c (w + c psi) + J_c psi)

    The ODE has constant coefficients, so the state ``(w, psi, w', psi')`` at L is
    ``expm(A L)`` times its value at 0, where only ``w'(0)``, ``psi'(0)`` are free: the two
    boundary conditions at L are a 2x2 system whose determinant is ``D(omega)``.

    ``rotary_inertia=False`` drops the ``rho I`` term (Han et al.'s shear beam); with a very
    stiff shear modulus as well the equations become Euler–Bernoulli's (a check of the
    boundary conditions against :func:`tip_mass_root`).
    """
    p = timoshenko_parameters(cfg)
    b = body or TipBody()
    kGA, EI = p["k"] * p["G"] * p["A"], p["E"] * p["I"]
    rhoA, L = p["rho"] * p["A"], p["L"]
    rhoI = p["rho"] * p["I"] if rotary_inertia else 0.0

    def D(omega: float) -> float:
        w2 = omega * omega
        # state (w, psi, w', psi'): w'' = psi' - omega^2 rho A w / kGA,
        # psi'' = (-kGA (w' - psi) - omega^2 rho I psi) / EI
        A = np.array([
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [-w2 * rhoA / kGA, 0.0, 0.0, 1.0],
            [0.0, (kGA - w2 * rhoI) / EI, -kGA / EI, 0.0],
        ])
        wL, pL, dwL, dpL = expm(A * L)[:, 2:]
        tip = wL + b.offset * pL
        r1 = kGA * (dwL - pL) - w2 * b.mass * tip
        r2 = EI * dpL - w2 * (b.mass * b.offset * tip + b.inertia * pL)
        return float(r1[0] * r2[1] - r1[1] * r2[0])

    return D


def timoshenko_f1(cfg: TubeConfig, body: TipBody | None = None, *, rotary_inertia: bool = True) -> float:
    """First bending frequency (Hz) of the clamped-free Timoshenko tube with a tip body.

    Solves ``D(omega) = 0`` (:func:`timoshenko_frequency_function`) numerically: the first
    sign change on a grid (steps of 0.5 %) up to just above the bare Euler–Bernoulli frequency,
    which bounds it (shear, rotary inertia and a tip body only lower it: Rayleigh's
    principle), refined by Brent's method.

    Parameters
    ----------
    cfg : TubeConfig
        Tube geometry and material (the holder is not read: pass it as ``body``).
    body : TipBody, optional
        Rigid body on the top; ``None`` is a bare tube, :func:`holder_body` the config's holder.
    rotary_inertia : bool
        Keep the ``rho I`` term of the section (Timoshenko); ``False`` is the shear beam.

    Returns
    -------
    float
        First bending frequency, Hz (843.05 Hz for ``configs/tube-nominal.yaml``).
    """
    D = timoshenko_frequency_function(cfg, body, rotary_inertia=rotary_inertia)
    w_eb = 2 * np.pi * euler_bernoulli_f1(cfg)
    grid = w_eb * np.linspace(0.005, 1.02, 204)  # 2 % above the bound: a root at it is found
    vals = [D(w) for w in grid]
    for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:], strict=True):
        if fa * fb < 0:
            return float(brentq(D, a, b, xtol=1e-9 * a) / (2 * np.pi))
    raise ValueError("no Timoshenko bending root below the bare Euler-Bernoulli frequency")


def chen_deflection(cfg: TubeConfig, volts: float = 1.0) -> float:
    """Chen (1992) static tip deflection for ±V on opposite quadrants (twin-electrode mode).

    ``dx = 2 sqrt(2) |d31| V L^2 / (pi D h)``, D the mean diameter, h the wall.
    """
    t = cfg.tube
    D = t.outer_diameter - t.wall
    return float(2 * np.sqrt(2) * abs(d31(cfg.material_data)) * volts * t.length**2 / (np.pi * D * t.wall))


def eccentric_section(tube: Tube) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact area, centroid and second-moment tensor of the eccentric annulus.

    The section is the outer disk (radius r_o, centred on the axis) minus the bore (radius
    r_i, centred at the offset e = (ex, ey)). In closed form::

        A   = pi (r_o^2 - r_i^2)
        c   = -e r_i^2 / (r_o^2 - r_i^2)
        I_0 = pi (r_o^4 - r_i^4) / 4 * 1 - pi r_i^2 e e^T      (about the axis)
        I_c = I_0 - A c c^T                                   (about the centroid)

    with ``I = int p p^T dA`` (so ``I_c[0, 0] = int (x - c_x)^2 dA``, the second moment for
    bending about y).

    Returns
    -------
    A : float
        m^2.
    c : (2,) array
        Centroid, m.
    I_c : (2, 2) array
        m^4.
    """
    ro, ri = tube.r_out, tube.r_in
    e = np.asarray(tube.eccentricity, float)
    A = np.pi * (ro**2 - ri**2)
    c = -e * ri**2 / (ro**2 - ri**2)
    I0 = 0.25 * np.pi * (ro**4 - ri**4) * np.eye(2) - np.pi * ri**2 * np.outer(e, e)
    return float(A), c, I0 - A * np.outer(c, c)


def beam_static_gain(cfg: TubeConfig, n_gauss: int = 64) -> np.ndarray:
    """(2, 2) static gain (m/V) of the Euler–Bernoulli tube with the exact eccentric section.

    Plane sections, uniform modulus: the axial strain is ``eps_0 + kappa . (p - c)`` and the
    stress ``Y (eps - eps_p)`` has no resultant force or moment about the centroid c, so

        kappa = I_c^-1 int eps_p (p - c) dA,     eps_p = d31 E_p,

    the curvature being uniform along the clamped-free tube. The free strain ``eps_p`` comes
    from the field along the poling direction, taken radial and uniform across the local wall
    thickness ``h(theta) = r_o - r_in(theta)``: ``E_p = -+V(theta) / h(theta)`` (inward /
    outward poling; ``E = -grad phi`` points from the outer electrode at V to the grounded
    bore). ``V(theta)`` is the electrode potential per volt of input (twin-electrode drive with
    the config's drive imbalance, electrode arcs at :meth:`Tube.electrode_centres`); the gaps
    are unpowered (no fringing field: a single shifted quadrant is overestimated, a rotation
    of the whole pattern and the bore offset are not affected). The r-integrals are exact;
    each electrode arc is integrated in theta by Gauss–Legendre quadrature.

    The output point moves by ``-kappa (L^2 / 2 + L H)``, H the height of the output point
    above the tube top (the rigid holder turns with the top's slope). Only the ratio of the
    entries (the coupling) is used as a reference; the magnitude is Chen-like.

    Parameters
    ----------
    cfg : TubeConfig
        Tube (geometry, bore offset, electrode pattern, drive imbalance, poling), material
        (``d31`` only) and holder (height of the output point).
    n_gauss : int
        Gauss–Legendre points per electrode arc.

    Returns
    -------
    (2, 2) array
        ``w = G u``, m/V: columns u_x, u_y; rows w_x, w_y. For ``configs/tube-test.yaml``'s
        30 um bore offset alone, ``|G_yx| / |G_xx|`` is -58.39 dB.
    """
    t = cfg.tube
    ro, ri = t.r_out, t.r_in
    ex, ey = t.eccentricity
    _, c, Ic = eccentric_section(t)
    half = 0.25 * np.pi - 0.5 * np.radians(t.electrode_gap_deg)
    xg, wg = np.polynomial.legendre.leggauss(n_gauss)
    pol = 1.0 if t.poling == "inward" else -1.0
    dx, dy = t.drive_imbalance
    volts = {"x+": (1 + dx, 0.0), "x-": (-(1 - dx), 0.0), "y+": (0.0, 1 + dy), "y-": (0.0, -(1 - dy))}
    centres = t.electrode_centres()
    F = np.zeros((2, 2))  # int E_p (p - c) dA per volt of (u_x, u_y), columns
    for name in QUADRANTS:
        th = centres[name] + half * xg
        w = half * wg
        # bore boundary: |r (cos, sin) - e| = r_i
        ec = ex * np.cos(th) + ey * np.sin(th)
        es = -ex * np.sin(th) + ey * np.cos(th)
        rin = ec + np.sqrt(ri**2 - es**2)
        h = ro - rin
        m0 = (ro**2 - rin**2) / 2 / h  # int_rin^ro r dr / h
        m1 = (ro**3 - rin**3) / 3 / h  # int_rin^ro r^2 dr / h
        mom = np.array([np.sum(w * (m1 * np.cos(th) - m0 * c[0])),
                        np.sum(w * (m1 * np.sin(th) - m0 * c[1]))])
        F += pol * np.outer(mom, volts[name])
    kappa = d31(cfg.material_data) * np.linalg.solve(Ic, F)
    H = 0.0 if cfg.holder is None else cfg.holder.height + cfg.holder.sample_height
    return -kappa * (0.5 * t.length**2 + t.length * H)
